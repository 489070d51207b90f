//! Winograd convolution for 3x3, stride-1, padding-1, single-group 2-D convolutions
//! (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016), in three tile
//! sizes:
//!
//! - F(2x2, 3x3): each 2x2 block of outputs from a 4x4 input tile with 16 products per
//!   (input, output) channel pair instead of 36 (2.25x fewer multiplies than direct);
//! - F(4x4, 3x3): each 4x4 block from a 6x6 tile with 36 products instead of 144 (4x fewer);
//! - F(6x6, 3x3): each 6x6 block from an 8x8 tile with 64 products instead of 324 (5.06x
//!   fewer), at the AVX-512 level only ([`Tile::running_at`]).
//!
//! The kernel is transformed to U = G g G^T (once per layer, in f64), the input tile to
//! V = B^T d B, the products become one GEMM over channels per tile position, and
//! Y = A^T M A gives the outputs. The transforms only add, subtract and scale by small
//! powers of two (F(4x4) also by 4, 5 and 8, F(6x6) by up to 21/4 and 32, all exact in
//! f32), so the rounding that differs from the direct sum is a few ulps for F(2x2) and
//! more for the larger tiles; all are held to the torch goldens. [`Tile`] says which runs.
//!
//! Work is split into blocks of whole rows of output tiles of one image; each output
//! element is produced in one block by a fixed sequence of operations, so results do not
//! depend on the thread count. A block is one thread's, or (F(6x6)) all the threads'
//! at once, its input transform, GEMMs and output transform each split among them.

use crate::gemm::SendPtr;
use crate::geom::ConvGeom;
use crate::isa::Isa;
use crate::packed::{line_offset, PackedMatrix, LINE};
use rayon::prelude::*;

/// The output tile of a Winograd convolution. F(4x4) does 1.78x fewer multiplies than
/// F(2x2) but rounds about 10x more (measured on 384-channel layers: 1.2e-5 against 1.1e-6
/// of the output scale, where a direct f32 sum is a few 1e-6); the model uses it only in
/// the update block, whose iterations do not amplify that error, and F(6x6) (1.27x fewer
/// again, about twice F(4x4)'s rounding) in the IGEV family's update block and the RAFT
/// family's ConvGRUs (docs/numerics.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tile {
    /// F(2x2, 3x3): 4x4 input tiles, 16 GEMMs.
    F2,
    /// F(4x4, 3x3): 6x6 input tiles, 36 GEMMs.
    F4,
    /// F(6x6, 3x3): 8x8 input tiles, 64 GEMMs (1.27x fewer multiplies than F(4x4), about
    /// twice its rounding; docs/numerics.md).
    F6,
}

impl Tile {
    /// Outputs per tile side.
    pub fn m(self) -> usize {
        match self {
            Tile::F2 => 2,
            Tile::F4 => 4,
            Tile::F6 => 6,
        }
    }

    /// The tile a layer that asks for this one runs on at kernel level `isa`: the
    /// environment's choice if it makes one (GREAT_KERNELS_WINOGRAD), else this one, but
    /// F(6x6) only at the AVX-512 level: its horizontal transforms gather columns 6
    /// apart, which only the AVX-512 permutes do in registers; below that level F(4x4)
    /// runs instead.
    pub fn running_at(self, isa: Isa) -> Tile {
        match forced_tile().unwrap_or(self) {
            Tile::F6 if isa.min(Isa::detected()) < Isa::Avx512 => Tile::F4,
            t => t,
        }
    }

    /// Input tile side, m + 2.
    fn t(self) -> usize {
        self.m() + 2
    }

    /// Tile positions (GEMMs per block).
    pub(crate) fn kk(self) -> usize {
        self.t() * self.t()
    }

    /// Whether a layer's threads share its blocks (see `run`): F(6x6) only, whose 64
    /// transformed kernels per channel pair (25 MB for a 384 -> 256 GRU layer) each block
    /// streams from memory. Measured in one process, shared and own blocks alternating,
    /// 30 calls each, on AMD EPYC Zen 5 at 2 threads: the GRU's F(6x6) layers' least time
    /// 5-7% lower shared (medians within the VM's noise), the F(4x4) layers' the same
    /// either way, a 128 -> 128 F(2x2) layer's 4% higher (its kernels are small; what the
    /// phases cost is not).
    fn shares_blocks(self) -> bool {
        self == Tile::F6
    }

    /// Output tiles per work block for `c` inputs and `o` outputs at kernel level `isa`:
    /// the block's transformed input is kk * C * tiles floats (6 MiB at C = 384 for both
    /// sizes at the base size). Where the kk transformed kernels are large (F(4x4) at C *
    /// O >= 48 Ki, 6.75 MiB and more, e.g. the GRUs' 384 -> 256 and 384 -> 128), each
    /// block streams all of them from L3, so at the AVX2 level more tiles per block (two
    /// or three rows instead of one at 1/4 resolution) amortise that: 5-10% faster on
    /// those layers, 4-7% slower on 128- and 192-channel ones (AMD EPYC Zen 2, sixth
    /// round; on Zen 5 at that level IGEV-Stereo's GRU step 0.211 s against 0.220-0.247 s
    /// with one row). At the AVX-512 level the transforms' traffic weighs more than the
    /// kernels': one row per block made the step 0.128-0.132 s against 0.141-0.142 s
    /// (the block's transformed input and products at 240 tiles, 13 + 9 MB a thread, did
    /// not stay in L3; AMD Zen 5).
    fn block_tiles(self, c: usize, o: usize, isa: Isa) -> usize {
        match self {
            Tile::F2 => 256,
            Tile::F4 if c * o >= 48 * 1024 && isa < Isa::Avx512 => 240,
            Tile::F4 => 112,
            Tile::F6 => 104,
        }
    }
}

/// A tile forced for every layer: `GREAT_KERNELS_WINOGRAD=2` F(2x2, 3x3), `=4` F(4x4, 3x3),
/// `=6` F(6x6, 3x3) (for tests and comparisons; F(6x6) at the AVX-512 level only);
/// otherwise each layer gets the tile it asks for (F(2x2) unless the model chose a larger
/// one, see [`crate::PreparedConv2d::with_winograd_tile`]), as [`Tile::running_at`] gives it.
fn forced_tile() -> Option<Tile> {
    static TILE: std::sync::OnceLock<Option<Tile>> = std::sync::OnceLock::new();
    *TILE.get_or_init(
        || match std::env::var("GREAT_KERNELS_WINOGRAD").as_deref() {
            Ok("2") => Some(Tile::F2),
            Ok("4") => Some(Tile::F4),
            Ok("6") => Some(Tile::F6),
            _ => None,
        },
    )
}

/// Whether the Winograd path computes this convolution (and is worth it: with few
/// channels the transforms cost more than the saved multiplies).
pub(crate) fn applies(g: &ConvGeom) -> bool {
    g.i[0] == 1
        && g.k == [1, 3, 3]
        && g.stride == [1, 1, 1]
        && g.pad == [0, 1, 1]
        && g.dil == [1, 1, 1]
        && g.groups == 1
        && g.c >= 16
        && g.o >= 16
}

/// The rows of G (t x 3) for each tile, applied in f64.
fn g_rows(tile: Tile) -> &'static [[f64; 3]] {
    match tile {
        Tile::F2 => &[
            [1.0, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, -0.5, 0.5],
            [0.0, 0.0, 1.0],
        ],
        Tile::F4 => &[
            [0.25, 0.0, 0.0],
            [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
            [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
            [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
            [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
            [0.0, 0.0, 1.0],
        ],
        // The points 0, +-1, +-2, +-1/2 and infinity.
        Tile::F6 => &[
            [1.0, 0.0, 0.0],
            [-2.0 / 9.0, -2.0 / 9.0, -2.0 / 9.0],
            [-2.0 / 9.0, 2.0 / 9.0, -2.0 / 9.0],
            [1.0 / 90.0, 1.0 / 45.0, 2.0 / 45.0],
            [1.0 / 90.0, -1.0 / 45.0, 2.0 / 45.0],
            [32.0 / 45.0, 16.0 / 45.0, 8.0 / 45.0],
            [32.0 / 45.0, -16.0 / 45.0, 8.0 / 45.0],
            [0.0, 0.0, 1.0],
        ],
    }
}

/// U = G g G^T for one 3x3 kernel into `u` (t x t, row-major), computed in f64, rounded
/// once: the plain statement of what [`transform_kernels`] computes, kept as its test.
#[cfg(test)]
fn transform_kernel(tile: Tile, g: &[f32], u: &mut [f32]) {
    let rows = g_rows(tile);
    let t = rows.len();
    // s = G g: t x 3
    let mut s = [[0f64; 3]; MAX_T];
    for (i, r) in rows.iter().enumerate() {
        for j in 0..3 {
            s[i][j] = (0..3).map(|k| r[k] * g[k * 3 + j] as f64).sum();
        }
    }
    for i in 0..t {
        for (j, r) in rows.iter().enumerate() {
            u[i * t + j] = (0..3).map(|k| s[i][k] * r[k]).sum::<f64>() as f32;
        }
    }
}

/// An input given as channel blocks (conceptually concatenated along channels), so a
/// caller can feed `cat([h, x])` without building it. Each part is [N, C_i, H, W], or
/// for a call on a band of rows ([`RowWindow`]) [N, C_i, H_i, W] holding rows
/// `row0_i .. row0_i + H_i` of the map, possibly in two pieces of rows one after the
/// other (a band's rows handed down from the band above, then its own).
pub(crate) struct Parts<'a> {
    parts: Vec<Part<'a>>,
    /// For each input channel: (part, channel within the part).
    map: Vec<(usize, usize)>,
}

/// One channel block: its channels and its pieces of rows (data, first map row, rows;
/// `usize::MAX` rows: the whole map's).
struct Part<'a> {
    ch: usize,
    segs: [RowPiece<'a>; MAX_SEGMENTS],
    n: usize,
}

/// Pieces of rows a part may come in.
pub(crate) const MAX_SEGMENTS: usize = 2;

/// A piece of a part's rows: its data, its first map row, its rows.
pub(crate) type RowPiece<'a> = (&'a [f32], usize, usize);

/// A channel plane of one image, as the pieces of rows its part holds.
#[derive(Clone, Copy)]
struct Plane<'a> {
    segs: [RowPiece<'a>; MAX_SEGMENTS],
    n: usize,
}

impl<'a> Plane<'a> {
    /// Map row `y` (one the part holds: the callers check that it holds the rows the
    /// window reads).
    #[inline(always)]
    fn row(&self, y: usize, wd: usize) -> &'a [f32] {
        for &(data, row0, rows) in &self.segs[..self.n] {
            if y >= row0 && y - row0 < rows {
                let r = y - row0;
                return &data[r * wd..(r + 1) * wd];
            }
        }
        panic!("row {y} outside the part's rows")
    }
}

impl<'a> Parts<'a> {
    /// Parts of `h` rows each (the whole map), their planes `data.len() / (N * C_i)` long.
    pub(crate) fn new(parts: Vec<(&'a [f32], usize)>) -> Self {
        Self::rows(
            parts
                .into_iter()
                .map(|(data, ch)| (data, ch, 0, usize::MAX))
                .collect(),
        )
    }

    /// Parts holding map rows `row0 .. row0 + rows` each ((data, channels, row0, rows)).
    pub(crate) fn rows(parts: Vec<(&'a [f32], usize, usize, usize)>) -> Self {
        Self::segments(
            parts
                .into_iter()
                .map(|(data, ch, row0, rows)| (ch, vec![(data, row0, rows)]))
                .collect(),
        )
    }

    /// Parts of channels `ch` each in pieces of rows (data, first map row, rows), at most
    /// [`MAX_SEGMENTS`] (checked by the callers).
    pub(crate) fn segments(parts: Vec<(usize, Vec<RowPiece<'a>>)>) -> Self {
        let parts: Vec<Part<'a>> = parts
            .into_iter()
            .map(|(ch, pieces)| {
                assert!(
                    (1..=MAX_SEGMENTS).contains(&pieces.len()),
                    "a part in {} pieces of rows",
                    pieces.len()
                );
                let mut segs = [(&[][..], 0, 0); MAX_SEGMENTS];
                segs[..pieces.len()].copy_from_slice(&pieces);
                Part {
                    ch,
                    segs,
                    n: pieces.len(),
                }
            })
            .collect();
        let map = parts
            .iter()
            .enumerate()
            .flat_map(|(p, part)| (0..part.ch).map(move |c| (p, c)))
            .collect();
        Self { parts, map }
    }

    /// Channel `ic`'s plane of image `img` (each piece `rows` x `wd`, `rows` the piece's
    /// or `h`).
    fn plane(&self, img: usize, ic: usize, h: usize, wd: usize) -> Plane<'a> {
        let (p, c) = self.map[ic];
        let part = &self.parts[p];
        let mut segs = [(&[][..], 0, 0); MAX_SEGMENTS];
        for (dst, &(data, row0, rows)) in segs.iter_mut().zip(&part.segs[..part.n]) {
            let rows = rows.min(h);
            let hw = rows * wd;
            let at = (img * part.ch + c) * hw;
            *dst = (&data[at..at + hw], row0, rows);
        }
        Plane { segs, n: part.n }
    }
}

/// The output tile rows a call computes of a map `full_h` rows high: `tiles` rows of
/// tiles from tile row `tile0` (map rows `m * tile0 ..`), read from parts that hold at
/// least the rows those tiles read (`m * tile0 - 1 .. m * (tile0 + tiles) + 1` inside
/// the map). Each tile is computed from its own input tile as on the whole map, so the
/// rows are the whole map's bits; the output holds just these rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct RowWindow {
    pub(crate) full_h: usize,
    pub(crate) tile0: usize,
    pub(crate) tiles: usize,
}

impl RowWindow {
    /// The whole map of `h` rows.
    fn whole(tile: Tile, h: usize) -> Self {
        Self {
            full_h: h,
            tile0: 0,
            tiles: h.div_ceil(tile.m()),
        }
    }

    /// Rows of the output: the window's tile rows, cut at the map's bottom.
    pub(crate) fn out_rows(&self, tile: Tile) -> usize {
        let m = tile.m();
        (m * (self.tile0 + self.tiles)).min(self.full_h) - (m * self.tile0).min(self.full_h)
    }

    /// The tile rows whose input rows lie in `[lo, hi)` or outside the map: the window a
    /// band holding those rows of its input gives (`None` when no tile does).
    pub(crate) fn inside(tile: Tile, full_h: usize, rows: (usize, usize)) -> Option<Self> {
        let (tile0, end) = tile_rows_inside(tile.m(), full_h, rows)?;
        Some(Self {
            full_h,
            tile0,
            tiles: end - tile0,
        })
    }
}

/// The output tile rows `[first, end)` (tiles of `m` rows) of a 3x3 layer over a map
/// `full_h` rows high whose input rows (`m t - 1 .. m t + m + 1` inside the map) all lie in
/// `[lo, hi)`: what a band holding those rows computes on its window, and what a plan of
/// bands counts on (`None` when no tile does).
pub fn tile_rows_inside(
    m: usize,
    full_h: usize,
    (lo, hi): (usize, usize),
) -> Option<(usize, usize)> {
    let reads = |t: usize| {
        let a = (m * t).saturating_sub(1);
        let b = (m * t + m + 1).min(full_h);
        lo <= a && b <= hi
    };
    let all = full_h.div_ceil(m.max(1));
    // Tiles above lo.saturating_sub(1) / m read a row above lo.
    let first = (lo.saturating_sub(1) / m.max(1)..all).find(|&t| reads(t))?;
    let end = (first..all).find(|&t| !reads(t)).unwrap_or(all);
    Some((first, end))
}

/// The transformed kernels of a layer: for each of the kk positions k of the tile, U[k]
/// (O x C) packed for the GEMM of the kernel level in use.
#[derive(Debug, Clone)]
pub(crate) struct WinogradWeights {
    tile: Tile,
    u: Vec<PackedMatrix>,
}

impl WinogradWeights {
    pub(crate) fn tile(&self) -> Tile {
        self.tile
    }

    pub(crate) fn isa(&self) -> Isa {
        self.u[0].isa()
    }

    /// Output channels.
    pub(crate) fn rows(&self) -> usize {
        self.u[0].rows()
    }
}

/// The transformed kernels of weights [O, C, 3, 3] for the tile in use; computed once per
/// layer by [`crate::PreparedConv2d`].
pub(crate) fn transform_weights(w: &[f32], o: usize, c: usize) -> WinogradWeights {
    let isa = Isa::current();
    transform_weights_for(Tile::F2.running_at(isa), isa, w, o, c)
}

pub(crate) fn transform_weights_for(
    tile: Tile,
    isa: Isa,
    w: &[f32],
    o: usize,
    c: usize,
) -> WinogradWeights {
    // Each U[k] is written straight into the GEMM's packed layout: a job is one panel of
    // MR output channels, whose MR kernels for one input channel are transformed together
    // (f64 lanes) and land as one contiguous run of MR floats in each of the kk matrices.
    // Transforming kernel by kernel into position-major order and repacking that after
    // was most of the load time (36 scattered stores per kernel, then a second pass).
    assert_eq!(
        w.len(),
        o * c * 9,
        "transform_weights_for: {o} x {c} x 3 x 3"
    );
    let kk = tile.kk();
    let isa = isa.min(Isa::detected());
    let mr = PackedMatrix::panel_rows(isa);
    let len = PackedMatrix::packed_len(isa, o, c);
    // Not zeroed first: the jobs write every element, the last panel's padding rows as
    // zeros (zeroing ~100 MB of transformed kernels on the calling thread was a third of
    // the load).
    let mut packed: Vec<Vec<f32>> = (0..kk).map(|_| Vec::with_capacity(len)).collect();
    let dst: Vec<SendPtr<f32>> = packed.iter_mut().map(|v| SendPtr(v.as_mut_ptr())).collect();
    (0..o.div_ceil(mr)).into_par_iter().for_each(|p| {
        let rows = mr.min(o - p * mr);
        let mut lanes = [[0f32; 9]; MAX_PANEL_ROWS];
        let mut u = [[0f32; MAX_PANEL_ROWS]; MAX_KK];
        for ic in 0..c {
            for (r, lane) in lanes.iter_mut().enumerate().take(rows) {
                let j = (p * mr + r) * c + ic;
                lane.copy_from_slice(&w[j * 9..(j + 1) * 9]);
            }
            transform_kernels(tile, &lanes, &mut u);
            for (k, d) in dst.iter().enumerate() {
                u[k][rows..mr].fill(0.0);
                // SAFETY: panel p's region [p * mr * c, (p + 1) * mr * c) of each U[k] is
                // this job's alone and within its capacity (ic * mr + mr <= mr * c).
                unsafe {
                    std::ptr::copy_nonoverlapping(
                        u[k].as_ptr(),
                        d.get().add(p * mr * c + ic * mr),
                        mr,
                    )
                };
            }
        }
    });
    let u = packed
        .into_iter()
        .map(|mut data| {
            // SAFETY: the jobs above wrote all `len` elements: every panel p, every input
            // channel, all mr rows.
            unsafe { data.set_len(len) };
            PackedMatrix::from_packed(isa, o, c, data)
        })
        .collect();
    WinogradWeights { tile, u }
}

/// The most rows a packed panel has at any level (8 for AVX-512).
const MAX_PANEL_ROWS: usize = 8;

/// The largest input tile side (F(6x6)'s 8) and its tile positions.
const MAX_T: usize = 8;
const MAX_KK: usize = MAX_T * MAX_T;

/// [`transform_kernel`] for up to [`MAX_PANEL_ROWS`] kernels at once, lane by lane the same
/// operations in the same order (so the same bits), laid out so the lanes vectorise:
/// `u[k][lane]` is position k of kernel `lane`'s U. Lanes past the caller's kernels are
/// transformed too (from whatever `g` holds there); the caller zeroes them before storing.
fn transform_kernels(
    tile: Tile,
    g: &[[f32; 9]; MAX_PANEL_ROWS],
    u: &mut [[f32; MAX_PANEL_ROWS]; MAX_KK],
) {
    const L: usize = MAX_PANEL_ROWS;
    let rows = g_rows(tile);
    let t = rows.len();
    let mut gl = [[0f64; L]; 9];
    for (e, col) in gl.iter_mut().enumerate() {
        for (l, v) in col.iter_mut().enumerate() {
            *v = g[l][e] as f64;
        }
    }
    // s = G g: t x 3 per lane; the sums start at -0.0 as `Iterator::sum` does, i.e.
    // they are ((a + b) + c).
    let mut s = [[[0f64; L]; 3]; MAX_T];
    for (i, r) in rows.iter().enumerate() {
        for j in 0..3 {
            for l in 0..L {
                s[i][j][l] = r[0] * gl[j][l] + r[1] * gl[3 + j][l] + r[2] * gl[6 + j][l];
            }
        }
    }
    for i in 0..t {
        for (j, r) in rows.iter().enumerate() {
            for l in 0..L {
                u[i * t + j][l] =
                    (s[i][0][l] * r[0] + s[i][1][l] * r[1] + s[i][2][l] * r[2]) as f32;
            }
        }
    }
}

/// Runs `$body` over spans `$lo .. $lo + $len` that cover 0 .. `$n`: whole spans of 16
/// where n >= 16, the last one moved back to end at n (its overlap with the one before is
/// computed twice, to the same values, so only for bodies that write each element from
/// inputs they do not write), else one span of n. The compiler's remainder loops ran
/// scalar: a row of 78 Winograd tiles left 14 of them, 18% of its elements, to it.
macro_rules! in_spans_of_16 {
    ($n:expr, |$lo:ident, $len:ident| $body:block) => {{
        let n: usize = $n;
        if n >= 16 {
            let mut at = 0;
            while at < n {
                let $lo = at.min(n - 16);
                let $len = 16;
                $body
                at = $lo + 16;
            }
        } else {
            let ($lo, $len) = (0, n);
            $body
        }
    }};
}

/// B^T applied down the columns of the tile's input rows (a zero row outside the image),
/// element by element, into rows 0..t of `out` (row stride `pw`, each row written at
/// offset 1: column 0 and the columns past the image stay zero). Every slice is cut to
/// `wd` first so the loops carry no bounds checks and vectorise. At AVX-512 (F(4x4),
/// F(6x6)) and AVX2 (F(4x4)) the passes are explicit vectors instead (`rows_bt6_avx512`,
/// `rows_bt8_avx512`, `rows_bt6_avx2`, the same operations): the compiler's loop kept
/// most of its 12-16 row pointers on the stack and reloaded them every vector, and the
/// input phase took 15-43% longer (AMD Zen 5). (Spans of 16 built as slices, as the
/// portable output transform's, measured slower here: the portable level keeps the
/// compiler's loop over the whole row.)
#[inline(always)]
fn input_rows(isa: Isa, tile: Tile, rows: &[&[f32]; MAX_T], out: &mut [f32], pw: usize, wd: usize) {
    // The SIMD arms take `isa` (off x86-64 there are none).
    let _ = isa;
    let mut outs = out.chunks_exact_mut(pw).map(|r| &mut r[1..wd + 1]);
    match tile {
        Tile::F2 => {
            // B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]]
            let d: [&[f32]; 4] = std::array::from_fn(|k| &rows[k][..wd]);
            let (o0, o1, o2, o3) = (
                outs.next().unwrap(),
                outs.next().unwrap(),
                outs.next().unwrap(),
                outs.next().unwrap(),
            );
            for i in 0..wd {
                let (d0, d1, d2, d3) = (d[0][i], d[1][i], d[2][i], d[3][i]);
                o0[i] = d0 - d2;
                o1[i] = d1 + d2;
                o2[i] = d2 - d1;
                o3[i] = d1 - d3;
            }
        }
        #[cfg(target_arch = "x86_64")]
        Tile::F4 if wd >= 16 && isa >= Isa::Avx512 => {
            // SAFETY: the level was detected on this CPU.
            unsafe { outlined::rows_bt6_avx512(rows, out, pw, wd) }
        }
        #[cfg(target_arch = "x86_64")]
        Tile::F4 if wd >= 8 && isa >= Isa::Avx2Fma => {
            // SAFETY: the level was detected on this CPU.
            unsafe { outlined::rows_bt6_avx2(rows, out, pw, wd) }
        }
        Tile::F4 => {
            // Named slices of one length (not arrays of slices): only this form compiled
            // without bounds checks, to vector code.
            let (d0, d1, d2) = (&rows[0][..wd], &rows[1][..wd], &rows[2][..wd]);
            let (d3, d4, d5) = (&rows[3][..wd], &rows[4][..wd], &rows[5][..wd]);
            let mut next = || &mut outs.next().unwrap()[..wd];
            let (o0, o1, o2, o3, o4, o5) = (next(), next(), next(), next(), next(), next());
            for i in 0..wd {
                let v = bt6([d0[i], d1[i], d2[i], d3[i], d4[i], d5[i]]);
                o0[i] = v[0];
                o1[i] = v[1];
                o2[i] = v[2];
                o3[i] = v[3];
                o4[i] = v[4];
                o5[i] = v[5];
            }
        }
        #[cfg(target_arch = "x86_64")]
        Tile::F6 if wd >= 16 && isa >= Isa::Avx512 => {
            // SAFETY: the level was detected on this CPU.
            unsafe { outlined::rows_bt8_avx512(rows, out, pw, wd) }
        }
        Tile::F6 => {
            let (d0, d1, d2, d3) = (
                &rows[0][..wd],
                &rows[1][..wd],
                &rows[2][..wd],
                &rows[3][..wd],
            );
            let (d4, d5, d6, d7) = (
                &rows[4][..wd],
                &rows[5][..wd],
                &rows[6][..wd],
                &rows[7][..wd],
            );
            let mut next = || &mut outs.next().unwrap()[..wd];
            let (o0, o1, o2, o3) = (next(), next(), next(), next());
            let (o4, o5, o6, o7) = (next(), next(), next(), next());
            for i in 0..wd {
                let v = bt8([d0[i], d1[i], d2[i], d3[i], d4[i], d5[i], d6[i], d7[i]]);
                o0[i] = v[0];
                o1[i] = v[1];
                o2[i] = v[2];
                o3[i] = v[3];
                o4[i] = v[4];
                o5[i] = v[5];
                o6[i] = v[6];
                o7[i] = v[7];
            }
        }
    }
}

/// The horizontal half of F(2x2)'s input transform for `run` tiles of one transformed
/// row (tile tc reads columns 2 tc .. 2 tc + 4). Separate slices, cut to length, so the
/// compiler sees no aliasing and no bounds checks and vectorises the strided reads.
#[inline(always)]
fn rows_bt4(ti: &[f32], d: [&mut [f32]; 4], run: usize) {
    let ti = &ti[..2 * run + 2];
    let [d0, d1, d2, d3] = d;
    let (d0, d1, d2, d3) = (
        &mut d0[..run],
        &mut d1[..run],
        &mut d2[..run],
        &mut d3[..run],
    );
    for tc in 0..run {
        let (e0, e1, e2, e3) = (ti[2 * tc], ti[2 * tc + 1], ti[2 * tc + 2], ti[2 * tc + 3]);
        d0[tc] = e0 - e2;
        d1[tc] = e1 + e2;
        d2[tc] = e2 - e1;
        d3[tc] = e1 - e3;
    }
}

/// The horizontal half of a larger tile's input transform for `run` tiles of one
/// transformed row: tile tc reads columns m tc .. m tc + T (T = m + 2), which `bt` maps
/// to its T values.
#[inline(always)]
fn rows_bt<const T: usize>(
    ti: &[f32],
    d: [&mut [f32]; T],
    run: usize,
    bt: impl Fn([f32; T]) -> [f32; T],
) {
    let m = T - 2;
    let ti = &ti[..m * run + 2];
    let mut d = d.map(|r| &mut r[..run]);
    for tc in 0..run {
        let v = bt(std::array::from_fn(|j| ti[m * tc + j]));
        for (row, x) in d.iter_mut().zip(v) {
            row[tc] = x;
        }
    }
}

/// [`rows_bt`] for F(4x4): tile tc reads columns 4 tc .. 4 tc + 6.
#[inline(always)]
fn rows_bt6(ti: &[f32], d: [&mut [f32]; 6], run: usize) {
    rows_bt(ti, d, run, bt6)
}

/// [`rows_bt`] for F(6x6): tile tc reads columns 6 tc .. 6 tc + 8 (the reference of the
/// AVX-512 version; no level runs F(6x6) on it).
#[inline(always)]
fn rows_bt8(ti: &[f32], d: [&mut [f32]; 8], run: usize) {
    rows_bt(ti, d, run, bt8)
}

/// [`rows_bt8`] at the level in use (16 tiles at a time in zmm registers at AVX-512,
/// whole groups with non-temporal stores where `stream`).
#[inline(always)]
fn hz_bt8(isa: Isa, stream: bool, ti: &[f32], d: [&mut [f32]; 8], run: usize) {
    // SAFETY: the level was detected on this CPU.
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512 {
        return unsafe { outlined::hz_bt8_avx512(ti, d, run, stream) };
    }
    let _ = (isa, stream);
    rows_bt8(ti, d, run);
}

/// [`rows_bt4`], 8 tiles at a time in AVX2 registers where the level has them (the same
/// operations in the same order, so the same bits), the rest one by one. On that path `ti`
/// must hold the columns of whole groups of 8 tiles (the row padding of [`Job::pw`]): a
/// last, partial group is computed whole into a local buffer.
#[inline(always)]
fn hz_bt4(isa: Isa, ti: &[f32], d: [&mut [f32]; 4], run: usize) {
    // SAFETY (both branches): the level was detected on this CPU.
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512 {
        return unsafe { outlined::hz_bt4_avx512(ti, d, run) };
    }
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx2Fma {
        return unsafe { outlined::hz_bt4_avx2(ti, d, run) };
    }
    let _ = isa;
    let [d0, d1, d2, d3] = d;
    rows_bt4(ti, [d0, d1, d2, d3], run);
}

/// [`rows_bt6`] as [`hz_bt4`] does [`rows_bt4`] (group g reads ti[32g .. 32g + 36]).
#[inline(always)]
fn hz_bt6(isa: Isa, ti: &[f32], d: [&mut [f32]; 6], run: usize) {
    // SAFETY (both branches): the level was detected on this CPU.
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512 {
        return unsafe { outlined::hz_bt6_avx512(ti, d, run) };
    }
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx2Fma {
        return unsafe { outlined::hz_bt6_avx2(ti, d, run) };
    }
    let _ = isa;
    let [d0, d1, d2, d3, d4, d5] = d;
    rows_bt6(ti, [d0, d1, d2, d3, d4, d5], run);
}

/// Calls `group(tile, outputs, count)` for groups of up to 16 tiles of `run`, each
/// writing `count` values to each output row: a first, partial group up to the first
/// cache line of the outputs, then whole lines (every row's outputs share their offset
/// in a line: the rows are whole panels apart), the last group what is left. A group
/// that straddled two lines cost two stores per row; the values are the same in any
/// grouping (each tile's lane is computed on its own).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn groups_of_16<const R: usize>(
    d: &mut [&mut [f32]; R],
    run: usize,
    group: impl Fn(usize, [*mut f32; R], usize),
) {
    assert!(d.iter().all(|r| r.len() >= run));
    let lead = line_offset(d[0]);
    let mut at = 0;
    while at < run {
        let count = if at == 0 && lead > 0 { lead } else { 16 }.min(run - at);
        // Each row has room for `run - at` values from `at` (asserted above).
        group(at, std::array::from_fn(|j| d[j][at..].as_mut_ptr()), count);
        at += count;
    }
}

/// Calls `group(tile, outputs)` for tiles 0, 8, 16, .. of `run`, each writing 8 values
/// to each output row: into `d` directly, the last partial group into a local buffer
/// whose first values are then copied.
#[inline(always)]
fn groups_of_8<const R: usize>(
    d: &mut [&mut [f32]; R],
    run: usize,
    group: impl Fn(usize, [*mut f32; R]),
) {
    assert!(d.iter().all(|r| r.len() >= run));
    let mut done = 0;
    while done + 8 <= run {
        // Each row has room for 8 values from `done` (asserted above).
        group(done, std::array::from_fn(|j| d[j][done..].as_mut_ptr()));
        done += 8;
    }
    if done < run {
        let mut tmp = [[0f32; 8]; R];
        group(done, tmp.each_mut().map(|r| r.as_mut_ptr()));
        for (dj, tj) in d.iter_mut().zip(&tmp) {
            dj[done..run].copy_from_slice(&tj[..run - done]);
        }
    }
}

/// The transforms' horizontal halves on 16 tiles in zmm registers, for the AVX-512 level:
/// the same operations in the same order as the scalar and AVX2 versions (so the same
/// bits), with the tile columns gathered by two-source permutes instead of the AVX2
/// path's 4-wide loads, and a last, partial group through masked stores (and loads)
/// instead of local buffers: the copies in and out of those buffers were the hottest
/// instructions of the Winograd block (a store-forwarding stall), and a 1/4-resolution
/// row of 78 tiles split into panels of 32 ends in a partial group at every panel edge.
/// The vertical passes of the output (A^T m) and input (B^T d) transforms on one vector of
/// tiles / columns, for a SIMD module: `$lanes` lanes of `$v` at once, each lane the
/// scalar definition's operations ([`at8`], [`at6`], [`bt8`], [`bt6`]) in their order, so
/// the same bits. Generated for the functions named after the lane count.
#[cfg(target_arch = "x86_64")]
macro_rules! vertical_columns {
    ($v:ty, $load:ident, $store:ident, $add:ident, $sub:ident, $mul:ident, $set1:ident, $lanes:literal: $($f:ident)*) => {
        $(vertical_columns!(@ $f, $v, $load, $store, $add, $sub, $mul, $set1, $lanes);)*
    };
    (@ col_at8, $v:ty, $load:ident, $store:ident, $add:ident, $sub:ident, $mul:ident, $set1:ident, $lanes:literal) => {
        /// F(6x6)'s vertical output transform of one column j for `$lanes` tiles from `lo`:
        /// out[a][lo..] = at8(m[j + 8i][lo..])[a].
        ///
        /// # Safety
        /// The module's level enabled in the caller this is inlined into; each m[i] valid
        /// for `$lanes` reads from `lo`, each out[a] for `$lanes` writes from `lo`.
        #[inline(always)]
        pub(super) unsafe fn col_at8(m: &[*const f32; 8], out: &[*mut f32; 6], lo: usize) {
            let ld = |i: usize| $load(m[i].add(lo));
            let (m0, m1, m2, m3) = (ld(0), ld(1), ld(2), ld(3));
            let (m4, m5, m6, m7) = (ld(4), ld(5), ld(6), ld(7));
            let (add, sub, mul) = ($add, $sub, $mul);
            let k = |v: f32| $set1(v);
            let (s12, d12) = (add(m1, m2), sub(m1, m2));
            let (s34, d34) = (add(m3, m4), sub(m3, m4));
            let (s56, d56) = (add(m5, m6), sub(m5, m6));
            let st = |a: usize, v: $v| $store(out[a].add(lo), v);
            st(0, add(add(add(m0, s12), s34), s56));
            st(1, add(add(d12, mul(k(2.0), d34)), mul(k(0.5), d56)));
            st(2, add(add(s12, mul(k(4.0), s34)), mul(k(0.25), s56)));
            st(3, add(add(d12, mul(k(8.0), d34)), mul(k(0.125), d56)));
            st(4, add(add(s12, mul(k(16.0), s34)), mul(k(0.0625), s56)));
            st(5, add(add(add(d12, mul(k(32.0), d34)), mul(k(0.03125), d56)), m7));
        }
    };
    (@ col_at6, $v:ty, $load:ident, $store:ident, $add:ident, $sub:ident, $mul:ident, $set1:ident, $lanes:literal) => {
        /// F(4x4)'s vertical output transform of one column j for `$lanes` tiles from `lo`:
        /// out[a][lo..] = at6(m[j + 6i][lo..])[a].
        ///
        /// # Safety
        /// As `col_at8`, with six runs and four rows.
        #[inline(always)]
        pub(super) unsafe fn col_at6(m: &[*const f32; 6], out: &[*mut f32; 4], lo: usize) {
            let ld = |i: usize| $load(m[i].add(lo));
            let (m0, m1, m2) = (ld(0), ld(1), ld(2));
            let (m3, m4, m5) = (ld(3), ld(4), ld(5));
            let (add, sub, mul) = ($add, $sub, $mul);
            let k = |v: f32| $set1(v);
            let (s12, d12) = (add(m1, m2), sub(m1, m2));
            let (s34, d34) = (add(m3, m4), sub(m3, m4));
            let st = |a: usize, v: $v| $store(out[a].add(lo), v);
            st(0, add(add(m0, s12), s34));
            st(1, add(d12, mul(k(2.0), d34)));
            st(2, add(s12, mul(k(4.0), s34)));
            st(3, add(add(d12, mul(k(8.0), d34)), m5));
        }
    };
    (@ col_bt8, $v:ty, $load:ident, $store:ident, $add:ident, $sub:ident, $mul:ident, $set1:ident, $lanes:literal) => {
        /// F(6x6)'s vertical input transform of `$lanes` columns from `i`: out[a][i..] =
        /// bt8(d[.][i..])[a].
        ///
        /// # Safety
        /// The module's level enabled in the caller this is inlined into; each d[k] valid
        /// for `$lanes` reads from `i`, each out[a] for `$lanes` writes from `i`.
        #[inline(always)]
        pub(super) unsafe fn col_bt8(d: &[*const f32; 8], out: &[*mut f32; 8], i: usize) {
            let ld = |k: usize| $load(d[k].add(i));
            let (d0, d1, d2, d3) = (ld(0), ld(1), ld(2), ld(3));
            let (d4, d5, d6, d7) = (ld(4), ld(5), ld(6), ld(7));
            let (add, sub, mul) = ($add, $sub, $mul);
            let k = |v: f32| $set1(v);
            let e1 = sub(add(d2, d6), mul(k(4.25), d4));
            let o1 = sub(add(d1, d5), mul(k(4.25), d3));
            let e2 = sub(add(mul(k(0.25), d2), d6), mul(k(1.25), d4));
            let o2 = sub(add(mul(k(0.5), d1), mul(k(2.0), d5)), mul(k(2.5), d3));
            let e3 = sub(add(mul(k(4.0), d2), d6), mul(k(5.0), d4));
            let o3 = sub(add(mul(k(2.0), d1), mul(k(0.5), d5)), mul(k(2.5), d3));
            let st = |a: usize, v: $v| $store(out[a].add(i), v);
            st(0, add(sub(d0, d6), mul(k(5.25), sub(d4, d2))));
            st(1, add(e1, o1));
            st(2, sub(e1, o1));
            st(3, add(e2, o2));
            st(4, sub(e2, o2));
            st(5, add(e3, o3));
            st(6, sub(e3, o3));
            st(7, add(sub(d7, d1), mul(k(5.25), sub(d3, d5))));
        }
    };
    (@ col_bt6, $v:ty, $load:ident, $store:ident, $add:ident, $sub:ident, $mul:ident, $set1:ident, $lanes:literal) => {
        /// F(4x4)'s vertical input transform of `$lanes` columns from `i`: out[a][i..] =
        /// bt6(d[.][i..])[a].
        ///
        /// # Safety
        /// As `col_bt8`, with six rows in and out.
        #[inline(always)]
        pub(super) unsafe fn col_bt6(d: &[*const f32; 6], out: &[*mut f32; 6], i: usize) {
            let ld = |k: usize| $load(d[k].add(i));
            let (d0, d1, d2) = (ld(0), ld(1), ld(2));
            let (d3, d4, d5) = (ld(3), ld(4), ld(5));
            let (add, sub, mul) = ($add, $sub, $mul);
            let k = |v: f32| $set1(v);
            let st = |a: usize, v: $v| $store(out[a].add(i), v);
            st(0, add(sub(mul(k(4.0), d0), mul(k(5.0), d2)), d4));
            st(1, add(add(sub(mul(k(-4.0), d1), mul(k(4.0), d2)), d3), d4));
            st(2, add(sub(sub(mul(k(4.0), d1), mul(k(4.0), d2)), d3), d4));
            st(3, add(add(sub(mul(k(-2.0), d1), d2), mul(k(2.0), d3)), d4));
            st(4, add(sub(sub(mul(k(2.0), d1), d2), mul(k(2.0), d3)), d4));
            st(5, add(sub(mul(k(4.0), d1), mul(k(5.0), d3)), d5));
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod simd512 {
    use std::arch::x86_64::*;

    /// The first `n` (at most 16) lanes.
    #[inline(always)]
    pub(super) fn lanes(n: usize) -> __mmask16 {
        if n >= 16 {
            0xFFFF
        } else {
            ((1u32 << n) - 1) as __mmask16
        }
    }

    /// Lane i of the result is lane i + 1 of `v`, lane 15 is `next`'s lane 0: the column
    /// one tile to the right.
    #[inline(always)]
    unsafe fn next_tile(next: __m512, v: __m512) -> __m512 {
        _mm512_castsi512_ps(_mm512_alignr_epi32::<1>(
            _mm512_castps_si512(next),
            _mm512_castps_si512(v),
        ))
    }

    /// The indices 0, step, 2 step, .. (16 of them) from `first`.
    #[inline(always)]
    unsafe fn strided(first: i32, step: i32) -> __m512i {
        let i: [i32; 16] = std::array::from_fn(|n| first + step * n as i32);
        _mm512_loadu_si512(i.as_ptr() as *const _)
    }

    /// Index vector: lanes 0..8 from `lo`, 8..16 from `hi`, each a stride-4 run.
    #[inline(always)]
    unsafe fn two_runs(lo: i32, hi: i32) -> __m512i {
        let i: [i32; 16] = std::array::from_fn(|n| {
            if n < 8 {
                lo + 4 * n as i32
            } else {
                hi + 4 * (n as i32 - 8)
            }
        });
        _mm512_loadu_si512(i.as_ptr() as *const _)
    }

    /// F(2x2): tile n of 16 reads ti[2n .. 2n + 4]; writes d[j][0..count] (count <= 16).
    ///
    /// # Safety
    /// AVX-512F enabled in the caller this is inlined into;
    /// ti valid for 49 reads, each d[j] for `count` writes.
    #[inline(always)]
    pub(super) unsafe fn bt4_x16(ti: *const f32, d: [*mut f32; 4], count: usize) {
        let (a0, a1) = (_mm512_loadu_ps(ti), _mm512_loadu_ps(ti.add(16)));
        let e0 = _mm512_permutex2var_ps(a0, strided(0, 2), a1);
        let e1 = _mm512_permutex2var_ps(a0, strided(1, 2), a1);
        let e2 = next_tile(_mm512_loadu_ps(ti.add(32)), e0);
        let e3 = next_tile(_mm512_loadu_ps(ti.add(33)), e1);
        let k = lanes(count);
        _mm512_mask_storeu_ps(d[0], k, _mm512_sub_ps(e0, e2));
        _mm512_mask_storeu_ps(d[1], k, _mm512_add_ps(e1, e2));
        _mm512_mask_storeu_ps(d[2], k, _mm512_sub_ps(e2, e1));
        _mm512_mask_storeu_ps(d[3], k, _mm512_sub_ps(e1, e3));
    }

    /// F(4x4): tile n of 16 reads ti[4n .. 4n + 6]; writes d[j][0..count] = bt6 row j,
    /// with the operations of [`super::bt6`] in its order.
    ///
    /// # Safety
    /// AVX-512F enabled in the caller this is inlined into;
    /// ti valid for 81 reads, each d[j] for `count` writes.
    #[inline(always)]
    pub(super) unsafe fn bt6_x16(ti: *const f32, d: [*mut f32; 6], count: usize) {
        // Arrays written out, not built by `from_fn` / `map`: those take the closure into a
        // function without this caller's target features, where the intrinsics do not
        // inline (`array::map` showed as 3.5% of a GRU loop).
        let a = [
            _mm512_loadu_ps(ti),
            _mm512_loadu_ps(ti.add(16)),
            _mm512_loadu_ps(ti.add(32)),
            _mm512_loadu_ps(ti.add(48)),
        ];
        // Columns (0 | 1) and (2 | 3) of tiles 0..8, then of tiles 8..16.
        let (p01, p23) = (two_runs(0, 1), two_runs(2, 3));
        let lo01 = _mm512_permutex2var_ps(a[0], p01, a[1]);
        let lo23 = _mm512_permutex2var_ps(a[0], p23, a[1]);
        let hi01 = _mm512_permutex2var_ps(a[2], p01, a[3]);
        let hi23 = _mm512_permutex2var_ps(a[2], p23, a[3]);
        let c0 = _mm512_shuffle_f32x4::<0b01_00_01_00>(lo01, hi01);
        let c1 = _mm512_shuffle_f32x4::<0b11_10_11_10>(lo01, hi01);
        let c2 = _mm512_shuffle_f32x4::<0b01_00_01_00>(lo23, hi23);
        let c3 = _mm512_shuffle_f32x4::<0b11_10_11_10>(lo23, hi23);
        let c4 = next_tile(_mm512_loadu_ps(ti.add(64)), c0);
        let c5 = next_tile(_mm512_loadu_ps(ti.add(65)), c1);
        let k = |v: f32| _mm512_set1_ps(v);
        let (mul, add, sub) = (_mm512_mul_ps, _mm512_add_ps, _mm512_sub_ps);
        let o = [
            add(sub(mul(k(4.0), c0), mul(k(5.0), c2)), c4),
            add(add(sub(mul(k(-4.0), c1), mul(k(4.0), c2)), c3), c4),
            add(sub(sub(mul(k(4.0), c1), mul(k(4.0), c2)), c3), c4),
            add(add(sub(mul(k(-2.0), c1), c2), mul(k(2.0), c3)), c4),
            add(sub(sub(mul(k(2.0), c1), c2), mul(k(2.0), c3)), c4),
            add(sub(mul(k(4.0), c1), mul(k(5.0), c3)), c5),
        ];
        let m = lanes(count);
        for (dj, oj) in d.into_iter().zip(o) {
            _mm512_mask_storeu_ps(dj, m, oj);
        }
    }

    /// For column j (0..6) of 16 F(6x6) tiles (tile n reads ti[6n + j]): the index of
    /// 6n + j within its 32-float pair of loads, and the lanes whose column lies in the
    /// first pair (ti[0..32]) and in the second (ti[32..64]); the rest lie in the third.
    const BT8_COLUMNS: [([i32; 16], u16, u16); 6] = {
        let mut out = [([0i32; 16], 0u16, 0u16); 6];
        let mut j = 0;
        while j < 6 {
            let mut n = 0;
            while n < 16 {
                let f = 6 * n + j;
                out[j].0[n] = (f % 32) as i32;
                if f < 32 {
                    out[j].1 |= 1 << n;
                } else if f < 64 {
                    out[j].2 |= 1 << n;
                }
                n += 1;
            }
            j += 1;
        }
        out
    };

    /// F(6x6): tile n of 16 reads ti[6n .. 6n + 8]; writes d[j][0..count] = bt8 row j,
    /// with the operations of [`super::bt8`] in its order. Columns 0..6 come from three
    /// two-source permutes of ti[0..96] blended by lane, columns 6 and 7 are columns 0
    /// and 1 one tile on.
    ///
    /// With `stream`, a whole group (16 tiles) whose destinations are all on cache-line
    /// boundaries is written with non-temporal stores (see [`super::Job::stream_v`]); the
    /// caller fences them before another thread reads them.
    ///
    /// # Safety
    /// AVX-512F enabled in the caller this is inlined into;
    /// ti valid for 113 reads, each d[j] for `count` writes.
    #[inline(always)]
    pub(super) unsafe fn bt8_x16(ti: *const f32, d: [*mut f32; 8], count: usize, stream: bool) {
        let z = [
            _mm512_loadu_ps(ti),
            _mm512_loadu_ps(ti.add(16)),
            _mm512_loadu_ps(ti.add(32)),
            _mm512_loadu_ps(ti.add(48)),
            _mm512_loadu_ps(ti.add(64)),
            _mm512_loadu_ps(ti.add(80)),
        ];
        let mut c = [_mm512_setzero_ps(); 8];
        for (j, cj) in c.iter_mut().enumerate().take(6) {
            let (idx, in_a, in_b) = &BT8_COLUMNS[j];
            let idx = _mm512_loadu_si512(idx.as_ptr() as *const _);
            let a = _mm512_permutex2var_ps(z[0], idx, z[1]);
            let b = _mm512_permutex2var_ps(z[2], idx, z[3]);
            let far = _mm512_permutex2var_ps(z[4], idx, z[5]);
            *cj = _mm512_mask_blend_ps(*in_a, _mm512_mask_blend_ps(*in_b, far, b), a);
        }
        c[6] = next_tile(_mm512_loadu_ps(ti.add(96)), c[0]);
        c[7] = next_tile(_mm512_loadu_ps(ti.add(97)), c[1]);
        let k = |v: f32| _mm512_set1_ps(v);
        let (mul, add, sub) = (_mm512_mul_ps, _mm512_add_ps, _mm512_sub_ps);
        let e1 = sub(add(c[2], c[6]), mul(k(4.25), c[4]));
        let o1 = sub(add(c[1], c[5]), mul(k(4.25), c[3]));
        let e2 = sub(add(mul(k(0.25), c[2]), c[6]), mul(k(1.25), c[4]));
        let o2 = sub(add(mul(k(0.5), c[1]), mul(k(2.0), c[5])), mul(k(2.5), c[3]));
        let e3 = sub(add(mul(k(4.0), c[2]), c[6]), mul(k(5.0), c[4]));
        let o3 = sub(add(mul(k(2.0), c[1]), mul(k(0.5), c[5])), mul(k(2.5), c[3]));
        let o = [
            add(sub(c[0], c[6]), mul(k(5.25), sub(c[4], c[2]))),
            add(e1, o1),
            sub(e1, o1),
            add(e2, o2),
            sub(e2, o2),
            add(e3, o3),
            sub(e3, o3),
            add(sub(c[7], c[1]), mul(k(5.25), sub(c[3], c[5]))),
        ];
        // A non-temporal store needs its 64-byte line whole and aligned (else it faults).
        let lines = d.iter().fold(0, |a, &p| a | p as usize) % 64 == 0;
        if stream && count == 16 && lines {
            for (dj, oj) in d.into_iter().zip(o) {
                _mm512_stream_ps(dj, oj);
            }
            return;
        }
        let m = lanes(count);
        for (dj, oj) in d.into_iter().zip(o) {
            _mm512_mask_storeu_ps(dj, m, oj);
        }
    }

    /// For output vector v (0..6) of 16 F(6x6) tiles' 96 outputs (y[6n + q]): for each
    /// pair of rows (q0, q1), (q2, q3), (q4, q5) of at8, the two-source permute index
    /// that puts tile n's value of the pair at its place, and the lanes the second and
    /// third pairs fill.
    const AT8_OUTPUTS: [([[i32; 16]; 3], u16, u16); 6] = {
        let mut out = [([[0i32; 16]; 3], 0u16, 0u16); 6];
        let mut v = 0;
        while v < 6 {
            let mut l = 0;
            while l < 16 {
                let e = 16 * v + l;
                let (n, q) = (e / 6, e % 6);
                out[v].0[q / 2][l] = (n + 16 * (q % 2)) as i32;
                if q / 2 == 1 {
                    out[v].1 |= 1 << l;
                } else if q / 2 == 2 {
                    out[v].2 |= 1 << l;
                }
                l += 1;
            }
            v += 1;
        }
        out
    };

    /// F(6x6)'s horizontal output transform on `count` (<= 16) tiles: y[6n + q] =
    /// at8(r[.][n])[q] + bv with the operations of [`super::at8`] in its order (then ReLU
    /// when `relu`); reads r[j][0..count], writes y[0..6 count].
    ///
    /// # Safety
    /// AVX-512F enabled in the caller this is inlined into;
    /// each r[j] valid for `count` reads, y for 6 `count` writes.
    #[inline(always)]
    pub(super) unsafe fn at8_x16(
        r: [*const f32; 8],
        y: *mut f32,
        bv: f32,
        relu: bool,
        count: usize,
    ) {
        let mk = lanes(count);
        let ld = |j: usize| _mm512_maskz_loadu_ps(mk, r[j]);
        let m = [ld(0), ld(1), ld(2), ld(3), ld(4), ld(5), ld(6), ld(7)];
        let (add, sub, mul) = (_mm512_add_ps, _mm512_sub_ps, _mm512_mul_ps);
        let k = |v: f32| _mm512_set1_ps(v);
        let (s12, d12) = (add(m[1], m[2]), sub(m[1], m[2]));
        let (s34, d34) = (add(m[3], m[4]), sub(m[3], m[4]));
        let (s56, d56) = (add(m[5], m[6]), sub(m[5], m[6]));
        let b = k(bv);
        let q = [
            add(add(add(add(m[0], s12), s34), s56), b),
            add(add(add(d12, mul(k(2.0), d34)), mul(k(0.5), d56)), b),
            add(add(add(s12, mul(k(4.0), s34)), mul(k(0.25), s56)), b),
            add(add(add(d12, mul(k(8.0), d34)), mul(k(0.125), d56)), b),
            add(add(add(s12, mul(k(16.0), s34)), mul(k(0.0625), s56)), b),
            add(
                add(add(add(d12, mul(k(32.0), d34)), mul(k(0.03125), d56)), m[7]),
                b,
            ),
        ];
        let q = [
            relu_if(relu, q[0]),
            relu_if(relu, q[1]),
            relu_if(relu, q[2]),
            relu_if(relu, q[3]),
            relu_if(relu, q[4]),
            relu_if(relu, q[5]),
        ];
        for (v, (idx, second, third)) in AT8_OUTPUTS.iter().enumerate() {
            let ix = |p: usize| _mm512_loadu_si512(idx[p].as_ptr() as *const _);
            let p01 = _mm512_permutex2var_ps(q[0], ix(0), q[1]);
            let p23 = _mm512_permutex2var_ps(q[2], ix(1), q[3]);
            let p45 = _mm512_permutex2var_ps(q[4], ix(2), q[5]);
            let yv = _mm512_mask_blend_ps(*third, _mm512_mask_blend_ps(*second, p01, p23), p45);
            _mm512_mask_storeu_ps(y.add(16 * v), lanes((6 * count).saturating_sub(16 * v)), yv);
        }
    }

    vertical_columns!(__m512, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_add_ps, _mm512_sub_ps, _mm512_mul_ps, _mm512_set1_ps, 16: col_at8 col_at6 col_bt8 col_bt6);

    /// ReLU with `relu_f`'s bits, as the AVX2 version.
    #[inline(always)]
    unsafe fn relu_if(relu: bool, x: __m512) -> __m512 {
        if relu {
            _mm512_max_ps(_mm512_setzero_ps(), x)
        } else {
            x
        }
    }

    /// F(2x2)'s horizontal output transform on `count` (<= 16) tiles, in
    /// [`super::rows_at4`]'s order; reads r[j][0..count], writes y[0..2 count].
    ///
    /// # Safety
    /// AVX-512F enabled in the caller this is inlined into;
    /// each r[j] valid for `count` reads, y for 2 `count` writes.
    #[inline(always)]
    pub(super) unsafe fn at4_x16(
        r: [*const f32; 4],
        y: *mut f32,
        bv: f32,
        relu: bool,
        count: usize,
    ) {
        let m = lanes(count);
        let ld = |j: usize| _mm512_maskz_loadu_ps(m, r[j]);
        let (a, b, c, d) = (ld(0), ld(1), ld(2), ld(3));
        let bias = _mm512_set1_ps(bv);
        let q0 = _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(a, b), c), bias);
        let q1 = _mm512_add_ps(_mm512_sub_ps(_mm512_sub_ps(b, c), d), bias);
        let (q0, q1) = (relu_if(relu, q0), relu_if(relu, q1));
        // 128-bit lane l of lo: tiles 4l, 4l + 1 as (q0, q1) pairs; of hi: 4l + 2, 4l + 3.
        let lo = _mm512_unpacklo_ps(q0, q1);
        let hi = _mm512_unpackhi_ps(q0, q1);
        let y0 = _mm512_permutex2var_ps(lo, lane_pairs(0), hi);
        let y1 = _mm512_permutex2var_ps(lo, lane_pairs(2), hi);
        _mm512_mask_storeu_ps(y, lanes(2 * count), y0);
        _mm512_mask_storeu_ps(y.add(16), lanes((2 * count).saturating_sub(16)), y1);
    }

    /// Index vector: 128-bit lane `l` of the first source, then of the second, then lane
    /// l + 1 of each.
    #[inline(always)]
    unsafe fn lane_pairs(l: i32) -> __m512i {
        let i: [i32; 16] = std::array::from_fn(|n| {
            let n = n as i32;
            let lane = l + n / 8;
            let src = (n / 4) % 2;
            16 * src + 4 * lane + n % 4
        });
        _mm512_loadu_si512(i.as_ptr() as *const _)
    }

    /// F(4x4)'s horizontal output transform on `count` (<= 16) tiles: y[4n + q] =
    /// at6(r[.][n])[q] + bv with the operations of [`super::at6`] in its order (then ReLU
    /// when `relu`); reads r[j][0..count], writes y[0..4 count].
    ///
    /// # Safety
    /// AVX-512F enabled in the caller this is inlined into;
    /// each r[j] valid for `count` reads, y for 4 `count` writes.
    #[inline(always)]
    pub(super) unsafe fn at6_x16(
        r: [*const f32; 6],
        y: *mut f32,
        bv: f32,
        relu: bool,
        count: usize,
    ) {
        let mk = lanes(count);
        let ld = |j: usize| _mm512_maskz_loadu_ps(mk, r[j]);
        let m = [ld(0), ld(1), ld(2), ld(3), ld(4), ld(5)];
        let (add, sub, mul) = (_mm512_add_ps, _mm512_sub_ps, _mm512_mul_ps);
        let k = |v: f32| _mm512_set1_ps(v);
        let (s12, d12) = (add(m[1], m[2]), sub(m[1], m[2]));
        let (s34, d34) = (add(m[3], m[4]), sub(m[3], m[4]));
        let b = k(bv);
        let q0 = add(add(add(m[0], s12), s34), b);
        let q1 = add(add(d12, mul(k(2.0), d34)), b);
        let q2 = add(add(s12, mul(k(4.0), s34)), b);
        let q3 = add(add(add(d12, mul(k(8.0), d34)), m[5]), b);
        let (q0, q1) = (relu_if(relu, q0), relu_if(relu, q1));
        let (q2, q3) = (relu_if(relu, q2), relu_if(relu, q3));
        // In-lane 4 x 4 transposes: 128-bit lane l of x_n holds tile 4l + n's 4 outputs.
        let t0 = _mm512_unpacklo_ps(q0, q1);
        let t1 = _mm512_unpackhi_ps(q0, q1);
        let t2 = _mm512_unpacklo_ps(q2, q3);
        let t3 = _mm512_unpackhi_ps(q2, q3);
        let x0 = _mm512_shuffle_ps::<0x44>(t0, t2);
        let x1 = _mm512_shuffle_ps::<0xEE>(t0, t2);
        let x2 = _mm512_shuffle_ps::<0x44>(t1, t3);
        let x3 = _mm512_shuffle_ps::<0xEE>(t1, t3);
        // Lanes (0, 1) and (2, 3) of x0 and x1, of x2 and x3; then tiles in order.
        let s0 = _mm512_shuffle_f32x4::<0b01_00_01_00>(x0, x1);
        let s1 = _mm512_shuffle_f32x4::<0b01_00_01_00>(x2, x3);
        let s2 = _mm512_shuffle_f32x4::<0b11_10_11_10>(x0, x1);
        let s3 = _mm512_shuffle_f32x4::<0b11_10_11_10>(x2, x3);
        let out = [
            _mm512_shuffle_f32x4::<0b10_00_10_00>(s0, s1),
            _mm512_shuffle_f32x4::<0b11_01_11_01>(s0, s1),
            _mm512_shuffle_f32x4::<0b10_00_10_00>(s2, s3),
            _mm512_shuffle_f32x4::<0b11_01_11_01>(s2, s3),
        ];
        for (i, v) in out.into_iter().enumerate() {
            _mm512_mask_storeu_ps(y.add(16 * i), lanes((4 * count).saturating_sub(16 * i)), v);
        }
    }
}

/// The horizontal input transforms on 8 tiles in ymm registers. The scalar versions read
/// each tile's columns with a stride of the tile size, which compiles to scalar loads and
/// stores (half of all Winograd transform time); here two 4-wide loads per register put
/// tiles n and n + 4 in its two lanes, and an in-lane 4x4 (F4) or 2-way (F2) transpose
/// gives one register per column of the tile for 8 consecutive tiles, in order.
#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;

    vertical_columns!(__m256, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps, _mm256_set1_ps, 8: col_at6 col_bt6);

    /// [ti[4a..4a+4] | ti[4b..4b+4]].
    #[inline(always)]
    unsafe fn pair(ti: *const f32, a: usize, b: usize) -> __m256 {
        _mm256_insertf128_ps::<1>(
            _mm256_castps128_ps256(_mm_loadu_ps(ti.add(a))),
            _mm_loadu_ps(ti.add(b)),
        )
    }

    /// F(2x2): tile n of 8 reads ti[2n .. 2n + 4]; writes d[j][0..8].
    ///
    /// # Safety
    /// AVX2 enabled in the caller this is inlined into;
    /// ti valid for 18 reads, each d[j] for 8 writes.
    #[inline(always)]
    pub(super) unsafe fn bt4_x8(ti: *const f32, d: [*mut f32; 4]) {
        // Lane 0 holds tiles 0..4 (ti[0..8]), lane 1 tiles 4..8 (ti[8..16]).
        let (x, y) = (pair(ti, 0, 8), pair(ti, 4, 12));
        let e0 = _mm256_shuffle_ps::<0x88>(x, y);
        let e1 = _mm256_shuffle_ps::<0xDD>(x, y);
        let (x, y) = (pair(ti, 2, 10), pair(ti, 6, 14));
        let e2 = _mm256_shuffle_ps::<0x88>(x, y);
        let e3 = _mm256_shuffle_ps::<0xDD>(x, y);
        _mm256_storeu_ps(d[0], _mm256_sub_ps(e0, e2));
        _mm256_storeu_ps(d[1], _mm256_add_ps(e1, e2));
        _mm256_storeu_ps(d[2], _mm256_sub_ps(e2, e1));
        _mm256_storeu_ps(d[3], _mm256_sub_ps(e1, e3));
    }

    /// F(4x4): tile n of 8 reads ti[4n .. 4n + 6]; writes d[j][0..8] = bt6 row j, with
    /// the operations of [`super::bt6`] in its order.
    ///
    /// # Safety
    /// AVX2 enabled in the caller this is inlined into;
    /// ti valid for 36 reads, each d[j] for 8 writes.
    #[inline(always)]
    pub(super) unsafe fn bt6_x8(ti: *const f32, d: [*mut f32; 6]) {
        // a_n = [tile n | tile n + 4], 4 columns each; a4's tiles give columns 4, 5.
        let a0 = pair(ti, 0, 16);
        let a1 = pair(ti, 4, 20);
        let a2 = pair(ti, 8, 24);
        let a3 = pair(ti, 12, 28);
        let a4 = pair(ti, 16, 32);
        let t0 = _mm256_unpacklo_ps(a0, a1);
        let t1 = _mm256_unpackhi_ps(a0, a1);
        let t2 = _mm256_unpacklo_ps(a2, a3);
        let t3 = _mm256_unpackhi_ps(a2, a3);
        let c0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let c1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let c2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let c3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u0 = _mm256_unpacklo_ps(a1, a2);
        let u2 = _mm256_unpacklo_ps(a3, a4);
        let c4 = _mm256_shuffle_ps::<0x44>(u0, u2);
        let c5 = _mm256_shuffle_ps::<0xEE>(u0, u2);
        let k = |v: f32| _mm256_set1_ps(v);
        let (mul, add, sub) = (_mm256_mul_ps, _mm256_add_ps, _mm256_sub_ps);
        let o = [
            add(sub(mul(k(4.0), c0), mul(k(5.0), c2)), c4),
            add(add(sub(mul(k(-4.0), c1), mul(k(4.0), c2)), c3), c4),
            add(sub(sub(mul(k(4.0), c1), mul(k(4.0), c2)), c3), c4),
            add(add(sub(mul(k(-2.0), c1), c2), mul(k(2.0), c3)), c4),
            add(sub(sub(mul(k(2.0), c1), c2), mul(k(2.0), c3)), c4),
            add(sub(mul(k(4.0), c1), mul(k(5.0), c3)), c5),
        ];
        for (dj, oj) in d.into_iter().zip(o) {
            _mm256_storeu_ps(dj, oj);
        }
    }

    /// ReLU with `relu_f`'s bits: max(0, x) returns x unless 0 > x, so NaN and -0 pass
    /// as they are.
    #[inline(always)]
    unsafe fn relu_if(relu: bool, x: __m256) -> __m256 {
        if relu {
            _mm256_max_ps(_mm256_setzero_ps(), x)
        } else {
            x
        }
    }

    /// F(2x2)'s horizontal output transform on 8 tiles: y[2n] = ra + rb + rc + bv,
    /// y[2n + 1] = rb - rc - rd + bv (in [`super::rows_at4`]'s order), interleaved; then
    /// ReLU when `relu`.
    ///
    /// # Safety
    /// AVX2 enabled in the caller this is inlined into;
    /// each r[j] valid for 8 reads, y for 16 writes.
    #[inline(always)]
    pub(super) unsafe fn at4_x8(r: [*const f32; 4], y: *mut f32, bv: f32, relu: bool) {
        let (a, b, c, d) = (
            _mm256_loadu_ps(r[0]),
            _mm256_loadu_ps(r[1]),
            _mm256_loadu_ps(r[2]),
            _mm256_loadu_ps(r[3]),
        );
        let bias = _mm256_set1_ps(bv);
        let q0 = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(a, b), c), bias);
        let q1 = _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(b, c), d), bias);
        let (q0, q1) = (relu_if(relu, q0), relu_if(relu, q1));
        // lo = tiles 0, 1 | 4, 5 and hi = tiles 2, 3 | 6, 7, each as (q0, q1) pairs.
        let lo = _mm256_unpacklo_ps(q0, q1);
        let hi = _mm256_unpackhi_ps(q0, q1);
        _mm256_storeu_ps(y, _mm256_permute2f128_ps::<0x20>(lo, hi));
        _mm256_storeu_ps(y.add(8), _mm256_permute2f128_ps::<0x31>(lo, hi));
    }

    /// F(4x4)'s horizontal output transform on 8 tiles: y[4n + q] = at6(r[.][n])[q] + bv,
    /// with the operations of [`super::at6`] in its order (then ReLU when `relu`), then
    /// a 4 x 8 transpose.
    ///
    /// # Safety
    /// AVX2 enabled in the caller this is inlined into;
    /// each r[j] valid for 8 reads, y for 32 writes.
    #[inline(always)]
    pub(super) unsafe fn at6_x8(r: [*const f32; 6], y: *mut f32, bv: f32, relu: bool) {
        let ld = |j: usize| _mm256_loadu_ps(r[j]);
        let m = [ld(0), ld(1), ld(2), ld(3), ld(4), ld(5)];
        let (add, sub, mul) = (_mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps);
        let k = |v: f32| _mm256_set1_ps(v);
        let (s12, d12) = (add(m[1], m[2]), sub(m[1], m[2]));
        let (s34, d34) = (add(m[3], m[4]), sub(m[3], m[4]));
        let b = k(bv);
        let q0 = add(add(add(m[0], s12), s34), b);
        let q1 = add(add(d12, mul(k(2.0), d34)), b);
        let q2 = add(add(s12, mul(k(4.0), s34)), b);
        let q3 = add(add(add(d12, mul(k(8.0), d34)), m[5]), b);
        let (q0, q1) = (relu_if(relu, q0), relu_if(relu, q1));
        let (q2, q3) = (relu_if(relu, q2), relu_if(relu, q3));
        // In-lane 4 x 4 transposes: x_n = [tile n | tile n + 4], 4 outputs each.
        let t0 = _mm256_unpacklo_ps(q0, q1);
        let t1 = _mm256_unpackhi_ps(q0, q1);
        let t2 = _mm256_unpacklo_ps(q2, q3);
        let t3 = _mm256_unpackhi_ps(q2, q3);
        let x0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let x1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let x2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let x3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        _mm256_storeu_ps(y, _mm256_permute2f128_ps::<0x20>(x0, x1));
        _mm256_storeu_ps(y.add(8), _mm256_permute2f128_ps::<0x20>(x2, x3));
        _mm256_storeu_ps(y.add(16), _mm256_permute2f128_ps::<0x31>(x0, x1));
        _mm256_storeu_ps(y.add(24), _mm256_permute2f128_ps::<0x31>(x2, x3));
    }
}

/// The vertical half of F(2x2)'s output transform for one column j of the tile:
/// rows 0 and 1 of A^T m from the four products m[j], m[4 + j], m[8 + j], m[12 + j].
#[inline(always)]
fn cols_at4(src: [&[f32]; 4], top: &mut [f32], bot: &mut [f32], tx: usize) {
    let [m0, m1, m2, m3] = src;
    in_spans_of_16!(tx, |lo, len| {
        let (m0, m1) = (&m0[lo..lo + len], &m1[lo..lo + len]);
        let (m2, m3) = (&m2[lo..lo + len], &m3[lo..lo + len]);
        let (top, bot) = (&mut top[lo..lo + len], &mut bot[lo..lo + len]);
        for tc in 0..len {
            top[tc] = m0[tc] + m1[tc] + m2[tc];
            bot[tc] = m1[tc] - m2[tc] - m3[tc];
        }
    });
}

/// `relu_f(x)` when `relu`, else x: the scalar tails' twin of the SIMD `relu_if`.
#[inline(always)]
fn relu_if(relu: bool, x: f32) -> f32 {
    if relu {
        great_tensor::ops::relu_f(x)
    } else {
        x
    }
}

/// The horizontal half of F(2x2)'s output transform for one output row: the tile
/// columns' partial sums `r` -> 2 outputs per tile, interleaved into `y`, plus the bias,
/// then ReLU when `relu`; 8 tiles at a time in AVX2 registers where the level has them
/// (same bits).
#[inline(always)]
fn rows_at4(isa: Isa, r: [&[f32]; 4], y: &mut [f32], bv: f32, tx: usize, relu: bool) {
    // SAFETY (both branches): the level was detected on this CPU.
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512 {
        return unsafe { outlined::rows_at4_avx512(r, y, bv, tx, relu) };
    }
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx2Fma {
        return unsafe { outlined::rows_at4_avx2(r, y, bv, tx, relu) };
    }
    let _ = isa;
    rows_at4_from(r, y, bv, tx, relu, 0)
}

/// [`rows_at4`]'s tiles from `done` on, one by one (the portable level, and the SIMD
/// levels' last tiles).
#[inline(always)]
fn rows_at4_from(r: [&[f32]; 4], y: &mut [f32], bv: f32, tx: usize, relu: bool, done: usize) {
    let [ra, rb, rc, rd] = r.map(|r| &r[..tx]);
    let y = &mut y[..2 * tx];
    for tc in done..tx {
        y[2 * tc] = relu_if(relu, ra[tc] + rb[tc] + rc[tc] + bv);
        y[2 * tc + 1] = relu_if(relu, rb[tc] - rc[tc] - rd[tc] + bv);
    }
}

/// [`rows_at4`] for F(4x4): 4 outputs per tile; 8 tiles at a time in AVX2 registers
/// where the level has them (same operations, same bits).
#[inline(always)]
fn rows_at6(isa: Isa, r: [&[f32]; 6], y: &mut [f32], bv: f32, tx: usize, relu: bool) {
    // SAFETY (both branches): the level was detected on this CPU.
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512 {
        return unsafe { outlined::rows_at6_avx512(r, y, bv, tx, relu) };
    }
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx2Fma {
        return unsafe { outlined::rows_at6_avx2(r, y, bv, tx, relu) };
    }
    let _ = isa;
    rows_at6_portable(r, y, bv, tx, relu)
}

/// [`rows_at4`] for F(6x6): 6 outputs per tile.
#[inline(always)]
fn rows_at8(isa: Isa, r: [&[f32]; 8], y: &mut [f32], bv: f32, tx: usize, relu: bool) {
    // SAFETY: the level was detected on this CPU.
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512 {
        return unsafe { outlined::rows_at8_avx512(r, y, bv, tx, relu) };
    }
    let _ = isa;
    rows_at8_portable(r, y, bv, tx, relu)
}

/// [`rows_at8`] at the portable level, tile by tile (the AVX-512 version's reference).
#[inline(always)]
fn rows_at8_portable(r: [&[f32]; 8], y: &mut [f32], bv: f32, tx: usize, relu: bool) {
    let r = r.map(|r| &r[..tx]);
    let y = &mut y[..6 * tx];
    for tc in 0..tx {
        let v = at8(std::array::from_fn(|j| r[j][tc]));
        for (q, x) in v.into_iter().enumerate() {
            y[6 * tc + q] = relu_if(relu, x + bv);
        }
    }
}

/// [`rows_at6`] at the portable level, tile by tile.
#[inline(always)]
fn rows_at6_portable(r: [&[f32]; 6], y: &mut [f32], bv: f32, tx: usize, relu: bool) {
    let r = r.map(|r| &r[..tx]);
    let y = &mut y[..4 * tx];
    let [r0, r1, r2, r3, r4, r5] = r;
    for tc in 0..tx {
        let v = at6([r0[tc], r1[tc], r2[tc], r3[tc], r4[tc], r5[tc]]);
        for (q, x) in v.into_iter().enumerate() {
            y[4 * tc + q] = relu_if(relu, x + bv);
        }
    }
}

/// The SIMD levels' row loops of the horizontal transforms, one function per level with
/// the group bodies of `simd512` / `simd` inlined into it (`inline(never)` asks for them
/// to stay apart from the Winograd block; the compiler still merges some of the AVX-512
/// ones into it). Measured against the earlier form, where each group body was a
/// `target_feature` function of its own and the loops lived in the block: the F(4x4)
/// input transform 10-20% faster on AMD Zen 5 (perf had put its time on stack reloads in
/// the block), the same bits. Calling them through a pointer to force them apart was no
/// better on the GRU's large layers.
#[cfg(target_arch = "x86_64")]
mod outlined {
    use super::*;

    /// Pointers to value `at` of each row (each at least `at + 1` long, or `at` = its
    /// length), by a plain loop: `array::map` with a closure was not inlined here (3.5% of
    /// a GRU loop in calls to it).
    #[inline(always)]
    fn at_each<const N: usize>(r: &[&[f32]; N], at: usize) -> [*const f32; N] {
        let mut p = [std::ptr::null(); N];
        for j in 0..N {
            p[j] = r[j][at..].as_ptr();
        }
        p
    }

    /// The horizontal input transform's row loop at one level: `$name(ti, d, run)` runs
    /// `$group` (`$simd::$body`, `$t` destinations, `$lanes` tiles a group) over the run's
    /// groups, reading ti from `$m` columns a tile on.
    macro_rules! hz_row_loop {
        ($doc:literal, $name:ident, $feature:literal, $t:literal, $m:literal, 16, $body:path, $reads:literal $(, $arg:ident: $ty:ty)*) => {
            #[doc = $doc]
            ///
            /// # Safety
            /// The CPU must have the level's features.
            #[target_feature(enable = $feature)]
            #[inline(never)]
            pub(super) unsafe fn $name(ti: &[f32], mut d: [&mut [f32]; $t], run: usize $(, $arg: $ty)*) {
                // A group from tile `at` reads ti[m * at .. m * at + $reads], `at` < run.
                assert!(ti.len() >= $m * run + $reads - $m);
                // SAFETY: the level's features are enabled here; reads are in bounds
                // (asserted).
                let group = |at: usize, out: [*mut f32; $t], count: usize| unsafe {
                    $body(ti.as_ptr().add($m * at), out, count $(, $arg)*)
                };
                groups_of_16(&mut d, run, group)
            }
        };
        ($doc:literal, $name:ident, $feature:literal, $t:literal, $m:literal, 8, $body:path, $reads:literal) => {
            #[doc = $doc]
            ///
            /// # Safety
            /// The CPU must have the level's features.
            #[target_feature(enable = $feature)]
            #[inline(never)]
            pub(super) unsafe fn $name(ti: &[f32], mut d: [&mut [f32]; $t], run: usize) {
                // Group g reads ti[m * 8g .. m * 8g + $reads].
                assert!(ti.len() >= $m * run.next_multiple_of(8) + $reads - 8 * $m);
                // SAFETY: the level's features are enabled here; reads are in bounds
                // (asserted).
                let group = |at: usize, out: [*mut f32; $t]| unsafe {
                    $body(ti.as_ptr().add($m * at), out)
                };
                groups_of_8(&mut d, run, group)
            }
        };
    }
    hz_row_loop!(
        "[`hz_bt4`] at the AVX-512 level.",
        hz_bt4_avx512,
        "avx512f",
        4,
        2,
        16,
        simd512::bt4_x16,
        49
    );
    hz_row_loop!(
        "[`hz_bt4`] at the AVX2 level.",
        hz_bt4_avx2,
        "avx2,fma",
        4,
        2,
        8,
        simd::bt4_x8,
        18
    );
    hz_row_loop!(
        "[`hz_bt6`] at the AVX-512 level.",
        hz_bt6_avx512,
        "avx512f",
        6,
        4,
        16,
        simd512::bt6_x16,
        81
    );
    hz_row_loop!(
        "[`hz_bt8`] at the AVX-512 level (`stream`: see [`simd512::bt8_x16`]).",
        hz_bt8_avx512,
        "avx512f",
        8,
        6,
        16,
        simd512::bt8_x16,
        113,
        stream: bool
    );
    hz_row_loop!(
        "[`hz_bt6`] at the AVX2 level.",
        hz_bt6_avx2,
        "avx2,fma",
        6,
        4,
        8,
        simd::bt6_x8,
        36
    );

    /// The horizontal output transform's row loop at the AVX-512 level: `$name(r, y, bv,
    /// tx, relu)` runs `$body` on groups of 16 tiles, `$n` rows in, `$per` outputs a tile.
    macro_rules! rows_at_avx512 {
        ($doc:literal, $name:ident, $n:literal, $per:literal, $body:path) => {
            #[doc = $doc]
            ///
            /// # Safety
            /// The CPU must have AVX-512F.
            #[target_feature(enable = "avx512f")]
            #[inline(never)]
            pub(super) unsafe fn $name(
                r: [&[f32]; $n],
                y: &mut [f32],
                bv: f32,
                tx: usize,
                relu: bool,
            ) {
                assert!(r.iter().all(|rj| rj.len() >= tx));
                let y = &mut y[..$per * tx];
                for at in (0..tx).step_by(16) {
                    // SAFETY: AVX-512F is enabled here; `count` values read from each row
                    // and $per `count` written to y from tile `at` on, all inside.
                    unsafe {
                        $body(
                            at_each(&r, at),
                            y.as_mut_ptr().add($per * at),
                            bv,
                            relu,
                            (tx - at).min(16),
                        )
                    };
                }
            }
        };
    }
    /// The drivers of the vertical passes at one SIMD level (`$feature`, `$lanes` lanes a
    /// vector, the column functions of module `$m`): whole rows in spans of `$lanes` (the
    /// last one moved back to end at the row's end, as `in_spans_of_16`), the pointers
    /// computed once a column. The compiled slice loops they replace rebuilt their 12-16
    /// slices for every vector (about 60 of 90 instructions a span were address
    /// arithmetic and stack reloads): at AVX-512 the output phase ran 10-30% and the input
    /// phase 15-43% faster this way, a GRU step 6-9% (AMD Zen 5), the same bits.
    macro_rules! vertical_drivers {
        // Output: rs row t a + j (tx long, row stride tx) = the column function of the runs
        // ms[j + t i] (tx long), for the tile's t columns j and `$outs` rows a.
        (cols $name:ident, $feature:literal, $lanes:literal, $m:ident::$col:ident, $t:literal, $outs:literal) => {
            /// A vertical output transform of a (channel, tile row) at one level (see
            /// `vertical_drivers!`).
            ///
            /// # Safety
            /// The CPU must have the level's features.
            #[target_feature(enable = $feature)]
            #[inline(never)]
            pub(super) unsafe fn $name(ms: &[&[f32]; MAX_KK], rs: &mut [f32], tx: usize) {
                assert!(tx >= $lanes && rs.len() >= $t * $outs * tx);
                assert!(ms[..$t * $t].iter().all(|r| r.len() >= tx));
                let base = rs.as_mut_ptr();
                for j in 0..$t {
                    let m: [*const f32; $t] = std::array::from_fn(|i| ms[j + $t * i].as_ptr());
                    let out: [*mut f32; $outs] =
                        std::array::from_fn(|a| base.add(($t * a + j) * tx));
                    let mut at = 0;
                    while at < tx {
                        let lo = at.min(tx - $lanes);
                        // SAFETY: lo + $lanes <= tx: inside every run and row (asserted).
                        unsafe { $m::$col(&m, &out, lo) };
                        at = lo + $lanes;
                    }
                }
            }
        };
        // Input: the tile's t rows of `out` (row stride pw, each written at offset 1, as
        // `input_rows` lays them out) = the column function of rows[.][..wd].
        (rows $name:ident, $feature:literal, $lanes:literal, $m:ident::$col:ident, $t:literal) => {
            /// A vertical input transform of rows of `wd` columns at one level (see
            /// `vertical_drivers!`).
            ///
            /// # Safety
            /// The CPU must have the level's features.
            #[target_feature(enable = $feature)]
            #[inline(never)]
            pub(super) unsafe fn $name(
                rows: &[&[f32]; MAX_T],
                out: &mut [f32],
                pw: usize,
                wd: usize,
            ) {
                assert!(wd >= $lanes && pw > wd && out.len() >= $t * pw);
                assert!(rows[..$t].iter().all(|r| r.len() >= wd));
                let d: [*const f32; $t] = std::array::from_fn(|k| rows[k].as_ptr());
                let base = out.as_mut_ptr();
                let out: [*mut f32; $t] = std::array::from_fn(|a| base.add(a * pw + 1));
                let mut at = 0;
                while at < wd {
                    let i = at.min(wd - $lanes);
                    // SAFETY: i + $lanes <= wd: inside every row and output (asserted).
                    unsafe { $m::$col(&d, &out, i) };
                    at = i + $lanes;
                }
            }
        };
    }
    vertical_drivers!(cols cols_at8_avx512, "avx512f", 16, simd512::col_at8, 8, 6);
    vertical_drivers!(cols cols_at6_avx512, "avx512f", 16, simd512::col_at6, 6, 4);
    vertical_drivers!(rows rows_bt8_avx512, "avx512f", 16, simd512::col_bt8, 8);
    vertical_drivers!(rows rows_bt6_avx512, "avx512f", 16, simd512::col_bt6, 6);
    vertical_drivers!(cols cols_at6_avx2, "avx2,fma", 8, simd::col_at6, 6, 4);
    vertical_drivers!(rows rows_bt6_avx2, "avx2,fma", 8, simd::col_bt6, 6);

    rows_at_avx512!(
        "[`rows_at4`] at the AVX-512 level.",
        rows_at4_avx512,
        4,
        2,
        simd512::at4_x16
    );
    rows_at_avx512!(
        "[`rows_at6`] at the AVX-512 level.",
        rows_at6_avx512,
        6,
        4,
        simd512::at6_x16
    );
    rows_at_avx512!(
        "[`rows_at8`] at the AVX-512 level.",
        rows_at8_avx512,
        8,
        6,
        simd512::at8_x16
    );

    /// [`rows_at4`] at the AVX2 level.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    pub(super) unsafe fn rows_at4_avx2(
        r: [&[f32]; 4],
        y: &mut [f32],
        bv: f32,
        tx: usize,
        relu: bool,
    ) {
        assert!(r.iter().all(|rj| rj.len() >= tx));
        let y = &mut y[..2 * tx];
        let mut done = 0;
        while done + 8 <= tx {
            // SAFETY: AVX2 is enabled here; 8 values read from each row and 16 written
            // to y from tile `done` on, all inside (done + 8 <= tx).
            unsafe { simd::at4_x8(at_each(&r, done), y.as_mut_ptr().add(2 * done), bv, relu) };
            done += 8;
        }
        rows_at4_from(r, y, bv, tx, relu, done)
    }

    /// [`rows_at6`] at the AVX2 level.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    pub(super) unsafe fn rows_at6_avx2(
        r: [&[f32]; 6],
        y: &mut [f32],
        bv: f32,
        tx: usize,
        relu: bool,
    ) {
        assert!(r.iter().all(|rj| rj.len() >= tx));
        let y = &mut y[..4 * tx];
        let mut done = 0;
        while done + 8 <= tx {
            // SAFETY: AVX2 is enabled here; 8 values read from each r[j] and 32 written
            // to y from tile `done` on, all inside (done + 8 <= tx).
            unsafe { simd::at6_x8(at_each(&r, done), y.as_mut_ptr().add(4 * done), bv, relu) };
            done += 8;
        }
        if done < tx {
            // The last, partial group through local buffers.
            let rem = tx - done;
            let mut src = [[0f32; 8]; 6];
            for (sj, rj) in src.iter_mut().zip(&r) {
                sj[..rem].copy_from_slice(&rj[done..tx]);
            }
            let mut out = [0f32; 32];
            // SAFETY: as above, on the local buffers (8 values each, 32 out).
            unsafe {
                simd::at6_x8(
                    src.each_ref().map(|sj| sj.as_ptr()),
                    out.as_mut_ptr(),
                    bv,
                    relu,
                )
            };
            y[4 * done..].copy_from_slice(&out[..4 * rem]);
        }
    }
}

/// B^T d for F(4x4, 3x3):
/// B^T = [[4,0,-5,0,1,0],[0,-4,-4,1,1,0],[0,4,-4,-1,1,0],[0,-2,-1,2,1,0],[0,2,-1,-2,1,0],
/// [0,4,0,-5,0,1]].
#[inline(always)]
fn bt6(d: [f32; 6]) -> [f32; 6] {
    [
        4.0 * d[0] - 5.0 * d[2] + d[4],
        -4.0 * d[1] - 4.0 * d[2] + d[3] + d[4],
        4.0 * d[1] - 4.0 * d[2] - d[3] + d[4],
        -2.0 * d[1] - d[2] + 2.0 * d[3] + d[4],
        2.0 * d[1] - d[2] - 2.0 * d[3] + d[4],
        4.0 * d[1] - 5.0 * d[3] + d[5],
    ]
}

/// A^T m for F(4x4, 3x3): A^T = [[1,1,1,1,1,0],[0,1,-1,2,-2,0],[0,1,1,4,4,0],[0,1,-1,8,-8,1]].
#[inline(always)]
fn at6(m: [f32; 6]) -> [f32; 4] {
    let (s12, d12) = (m[1] + m[2], m[1] - m[2]);
    let (s34, d34) = (m[3] + m[4], m[3] - m[4]);
    [
        m[0] + s12 + s34,
        d12 + 2.0 * d34,
        s12 + 4.0 * s34,
        d12 + 8.0 * d34 + m[5],
    ]
}

/// B^T d for F(6x6, 3x3) (points 0, +-1, +-2, +-1/2, infinity):
/// B^T = [[1,0,-21/4,0,21/4,0,-1,0], [0,1,1,-17/4,-17/4,1,1,0], [0,-1,1,17/4,-17/4,-1,1,0],
/// [0,1/2,1/4,-5/2,-5/4,2,1,0], [0,-1/2,1/4,5/2,-5/4,-2,1,0], [0,2,4,-5/2,-5,1/2,1,0],
/// [0,-2,4,5/2,-5,-1/2,1,0], [0,-1,0,21/4,0,-21/4,0,1]]; the rows in pairs that share
/// their even and odd parts.
#[inline(always)]
fn bt8(d: [f32; 8]) -> [f32; 8] {
    let e1 = d[2] + d[6] - 4.25 * d[4];
    let o1 = d[1] + d[5] - 4.25 * d[3];
    let e2 = 0.25 * d[2] + d[6] - 1.25 * d[4];
    let o2 = 0.5 * d[1] + 2.0 * d[5] - 2.5 * d[3];
    let e3 = 4.0 * d[2] + d[6] - 5.0 * d[4];
    let o3 = 2.0 * d[1] + 0.5 * d[5] - 2.5 * d[3];
    [
        d[0] - d[6] + 5.25 * (d[4] - d[2]),
        e1 + o1,
        e1 - o1,
        e2 + o2,
        e2 - o2,
        e3 + o3,
        e3 - o3,
        d[7] - d[1] + 5.25 * (d[3] - d[5]),
    ]
}

/// A^T m for F(6x6, 3x3): A^T = [[1,1,1,1,1,1,1,0], [0,1,-1,2,-2,1/2,-1/2,0],
/// [0,1,1,4,4,1/4,1/4,0], [0,1,-1,8,-8,1/8,-1/8,0], [0,1,1,16,16,1/16,1/16,0],
/// [0,1,-1,32,-32,1/32,-1/32,1]].
#[inline(always)]
fn at8(m: [f32; 8]) -> [f32; 6] {
    let (s12, d12) = (m[1] + m[2], m[1] - m[2]);
    let (s34, d34) = (m[3] + m[4], m[3] - m[4]);
    let (s56, d56) = (m[5] + m[6], m[5] - m[6]);
    [
        m[0] + s12 + s34 + s56,
        d12 + 2.0 * d34 + 0.5 * d56,
        s12 + 4.0 * s34 + 0.25 * s56,
        d12 + 8.0 * d34 + 0.125 * d56,
        s12 + 16.0 * s34 + 0.0625 * s56,
        d12 + 32.0 * d34 + 0.03125 * d56 + m[7],
    ]
}

/// This thread's block buffers are freed (see [`crate::release_thread_buffers`]).
pub(crate) fn release_scratch() {
    SCRATCH.with(|s| *s.borrow_mut() = Scratch::default());
}

/// The shared blocks' buffers are freed (see [`crate::release_thread_buffers`]), unless
/// a call holds them now.
pub(crate) fn release_shared() {
    if let Some(mut b) = take_shared() {
        *b = SharedBufs::default();
    }
}

/// Bytes of the shared blocks' buffers (0 while a call holds them).
pub(crate) fn shared_bytes() -> usize {
    take_shared().map_or(0, |b| (b.v.capacity() + b.m.capacity()) * 4)
}

/// Bytes of block buffers this thread keeps.
pub(crate) fn scratch_bytes() -> usize {
    SCRATCH.with(|s| {
        let s = s.borrow();
        [&s.zero, &s.v, &s.m, &s.rows, &s.out]
            .iter()
            .map(|b| b.capacity() * 4)
            .sum()
    })
}

/// Per-thread buffers of one work block.
#[derive(Default)]
struct Scratch {
    /// A row of zeros: the input rows above and below the image.
    zero: Vec<f32>,
    v: Vec<f32>,
    m: Vec<f32>,
    rows: Vec<f32>,
    out: Vec<f32>,
}

impl Scratch {
    /// Grows each buffer to at least its size in `sizes` (zero, v, m, rows, out); a block
    /// uses only the prefix it needs and writes every element before reading it (the zero
    /// row stays zero), so nothing is cleared between calls.
    fn reserve(&mut self, sizes: [usize; 5]) {
        for (buf, n) in [
            &mut self.zero,
            &mut self.v,
            &mut self.m,
            &mut self.rows,
            &mut self.out,
        ]
        .into_iter()
        .zip(sizes)
        {
            grow(buf, n);
        }
    }
}

/// `buf` grown to at least `n` floats (never shrunk: a block uses the prefix it needs).
fn grow(buf: &mut Vec<f32>, n: usize) {
    if buf.len() < n {
        buf.resize(n, 0.0);
    }
}

thread_local! {
    /// Each worker thread's buffers, kept between calls: allocating and zeroing ~8 MB per
    /// rayon split of every call showed as 4% of a GREAT-IGEV run in memset (6.4% -> 2.3%
    /// with this). Blocks run no nested parallel work, so a thread holds one borrow at a
    /// time.
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// Work blocks per image for `ty` rows of `tx` tiles in each of `n` images: blocks of
/// at most about `max_tiles` tiles, and a total over the images that is a multiple of the
/// thread count where there are rows enough (12 tile rows in blocks of at most 4 rows
/// would be 3 blocks for 2 threads). Block b of an image covers tile rows
/// b * ty / blocks .. (b + 1) * ty / blocks, so their row counts differ by one at most:
/// a 1/16-resolution GRU layer (6 rows of 20 tiles) had blocks of 5 + 1 rows that left
/// one of two threads idle for most of the call; now 3 + 3. Only the split of the work
/// changes: each output is computed the same way in any block.
fn blocks_per_image(ty: usize, tx: usize, max_tiles: usize, n: usize, threads: usize) -> usize {
    let ty = ty.max(1);
    let rows_max = (max_tiles / tx.max(1)).clamp(1, ty);
    let blocks = ty.div_ceil(rows_max);
    let n = n.max(1);
    if (n * blocks).is_multiple_of(threads) {
        return blocks;
    }
    // Round the block count up until every thread gets the same number of blocks
    // (bounded by one row per block).
    let total = (n * blocks).next_multiple_of(threads);
    total.div_ceil(n).min(ty)
}

/// Tile rows `r0 .. r0 + nr` of block `b` of `blocks` over `ty` rows.
fn block_span(b: usize, blocks: usize, ty: usize) -> (usize, usize) {
    let r0 = b * ty / blocks;
    (r0, (b + 1) * ty / blocks - r0)
}

/// What every work block of one call shares.
struct Job<'a> {
    x: &'a Parts<'a>,
    w: &'a WinogradWeights,
    bias: Option<&'a [f32]>,
    relu: bool,
    c: usize,
    o: usize,
    /// Rows of the output (from map row m * tile0).
    h: usize,
    /// Rows of the map (zero padding above row 0 and from this row on).
    full_h: usize,
    /// The first output tile row, of the map.
    tile0: usize,
    wd: usize,
    /// Images.
    n: usize,
    ty: usize,
    tx: usize,
    blocks_per_img: usize,
    products: SharedProducts<'a>,
    /// Whether the input transform writes v with non-temporal stores (F(6x6) at the
    /// AVX-512 level, on calls of more than one block): v (20 MB a block for a
    /// 384-channel GRU layer at 1/4 resolution) is far larger than L2, and written
    /// through the caches each line was first read from memory and evicted other data;
    /// streamed, the input transform of such a layer took 20-24% less time and the IGEV
    /// GRU step 1.5-3% less (least of 60 alternating steps; medians 2-7%, three runs; AMD
    /// EPYC Zen 5). A call of one block (the 1/8 and 1/16 levels) had no gain: its GEMMs
    /// read v back from L3 at once.
    stream_v: bool,
    /// Padded row length: one zero column left, and enough right for the last tile and
    /// the vector loads of the last group of tiles.
    pw: usize,
    out: SendPtr<f32>,
}

/// Runs the convolution into `out` ([N, O, H, W], write-only), with the transformed
/// kernels `w` of [`transform_weights`].
///
/// Work blocks are whole rows of output tiles of one image, so the transforms run along
/// image rows: the vertical half of each transform on contiguous rows, the horizontal
/// half with a stride of the tile size, both vectorisable. The block body is compiled
/// once per kernel level (AVX-512, AVX2+FMA, baseline) and the weights' level picks one:
/// the transforms only add and scale, so every level gives the same bits for them.
pub(crate) fn winograd_3x3(
    x: &Parts<'_>,
    w: &WinogradWeights,
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    winograd_3x3_act(x, w, bias, false, g, out)
}

/// [`winograd_3x3`], with ReLU applied as the outputs are stored when `relu` (the same
/// function as `great_tensor::ops::relu_f`, so the same bits as a separate pass).
pub(crate) fn winograd_3x3_act(
    x: &Parts<'_>,
    w: &WinogradWeights,
    bias: Option<&[f32]>,
    relu: bool,
    g: &ConvGeom,
    out: &mut [f32],
) {
    let window = RowWindow::whole(w.tile, g.i[1]);
    run(x, w, bias, relu, g, window, out, SharedProducts::None)
}

/// Where a call's GEMM products go besides the block's own buffer.
pub(crate) enum Products<'a> {
    /// Nowhere else.
    None,
    /// With the same transformed input, a second layer `side` that reads input channels
    /// `row0 .. row0 + side's C` only: its products are not transformed back but stored
    /// in `buf` ([k][o'][tile], tiles over all images in row-major order, position k
    /// from k * [`position_stride`]`(o' x tiles)`: at least kk times that) for an
    /// `Accumulate` call to finish. With `lead` > 0 the
    /// buffer holds `lead` more tile rows per image above this call's (products of the
    /// rows above, put there by the caller: a band's zr pass after the band above's).
    Store {
        side: &'a WinogradWeights,
        row0: usize,
        buf: &'a mut [f32],
        lead: usize,
    },
    /// The products of a `Store` call (same images, same tile, this layer's O outputs)
    /// are added to this layer's in the transformed domain before the output transform;
    /// `buf` is used up. The Store call made `store_ty` rows of tiles per image from
    /// `rows_before` tile rows above this call's first (0 and this call's rows when both
    /// calls cover the same tiles).
    Accumulate {
        buf: &'a mut [f32],
        store_ty: usize,
        rows_before: usize,
    },
}

/// [`Products`] as the work blocks share it (checked against the call's sizes).
#[derive(Clone, Copy)]
enum SharedProducts<'a> {
    None,
    /// (side layer, its first input channel, buffer, tile rows above this call's).
    Store(&'a WinogradWeights, usize, SendPtr<f32>, usize),
    /// (buffer, the Store call's tile rows per image, its tile rows above this call's).
    Accumulate(SendPtr<f32>, usize, usize),
}

/// [`winograd_3x3`] with a second layer's products stored, or earlier products added
/// (see [`Products`]).
pub(crate) fn winograd_3x3_with(
    x: &Parts<'_>,
    w: &WinogradWeights,
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
    products: Products<'_>,
) {
    winograd_3x3_rows(x, w, bias, false, g, None, out, products)
}

/// [`winograd_3x3_with`] on the tile rows of `window` (the whole map when `None`): `g`
/// gives the channels and the width (its rows are ignored with a window), `out` is
/// [N, O, window's rows, W], and the parts hold the rows the window reads.
#[allow(clippy::too_many_arguments)]
pub(crate) fn winograd_3x3_rows(
    x: &Parts<'_>,
    w: &WinogradWeights,
    bias: Option<&[f32]>,
    relu: bool,
    g: &ConvGeom,
    window: Option<RowWindow>,
    out: &mut [f32],
    products: Products<'_>,
) {
    let window = window.unwrap_or_else(|| RowWindow::whole(w.tile, g.i[1]));
    let shared = match products {
        Products::Store {
            side,
            row0,
            buf,
            lead,
        } => {
            assert_eq!(side.tile, w.tile, "side layer on another tile");
            assert!(
                row0 + side.u[0].depth() <= g.c,
                "side layer reads past the input"
            );
            let stored = g.n * (lead + window.tiles) * g.i[2].div_ceil(w.tile.m());
            assert!(buf.len() >= w.tile.kk() * position_stride(side.rows() * stored));
            SharedProducts::Store(side, row0, SendPtr(buf.as_mut_ptr()), lead)
        }
        Products::Accumulate {
            buf,
            store_ty,
            rows_before,
        } => {
            assert!(
                rows_before + window.tiles <= store_ty,
                "products of other tiles"
            );
            let stored = g.n * store_ty * g.i[2].div_ceil(w.tile.m());
            assert!(buf.len() >= w.tile.kk() * position_stride(g.o * stored));
            SharedProducts::Accumulate(SendPtr(buf.as_mut_ptr()), store_ty, rows_before)
        }
        Products::None => SharedProducts::None,
    };
    run(x, w, bias, relu, g, window, out, shared)
}

#[allow(clippy::too_many_arguments)]
fn run(
    x: &Parts<'_>,
    w: &WinogradWeights,
    bias: Option<&[f32]>,
    relu: bool,
    g: &ConvGeom,
    window: RowWindow,
    out: &mut [f32],
    products: SharedProducts<'_>,
) {
    let tile = w.tile;
    let (m, t, kk) = (tile.m(), tile.t(), tile.kk());
    let (c, o) = (g.c, g.o);
    let (h, wd) = (window.out_rows(tile), g.i[2]);
    let (ty, tx) = (window.tiles, wd.div_ceil(m));
    assert!(out.len() >= g.n * o * h * wd, "output of the window's rows");
    let threads = rayon::current_num_threads();
    // The threads share each block when the call's buffers are free (not taken by a
    // call this one runs inside of): blocks `threads` times larger, so each block's
    // transformed kernels stream from memory once for all of them, in the memory the
    // threads' own blocks would take.
    let shared = (threads > 1 && tile.shares_blocks())
        .then(take_shared)
        .flatten();
    let (max_tiles, even_over) = match shared {
        Some(_) => (threads * tile.block_tiles(c, o, w.isa()), 1),
        None => (tile.block_tiles(c, o, w.isa()), threads),
    };
    let blocks_per_img = blocks_per_image(ty, tx, max_tiles, g.n, even_over);
    // The largest block's tiles.
    let cap = ty.div_ceil(blocks_per_img) * tx;
    // Room for the last, partial column panel of every tile position's v[k].
    let cap_panels = w.u[0].panel_width().map_or(cap, |pn| cap.div_ceil(pn) * pn);
    let job = Job {
        x,
        w,
        bias,
        relu,
        c,
        o,
        h,
        full_h: window.full_h,
        tile0: window.tile0,
        wd,
        n: g.n,
        ty,
        tx,
        blocks_per_img,
        products,
        stream_v: tile == Tile::F6 && w.isa() >= Isa::Avx512 && g.n * blocks_per_img > 1,
        // + 112: the vector horizontal transforms read whole groups of tiles (AVX-512: 16
        // tiles, F4 81 columns from a group's first, F6 113), also past the last tile;
        // the extra columns are zeros.
        pw: m * tx + 112,
        out: SendPtr(out.as_mut_ptr()),
    };
    let isa = w.isa();
    // v and m are used from a cache line on (see `line_offset`): + LINE floats of room.
    let sizes = [
        wd,
        kk * position_stride(c * cap_panels) + LINE,
        kk * o * cap.next_multiple_of(LINE) + LINE,
        t * job.pw,
        (m * t + m * m) * tx,
    ];
    // One part of a block on this thread, its v and m in `bufs` (or its own scratch).
    let part_on_thread = |part: &BlockPart, bufs: Option<BlockBufs>| {
        SCRATCH.with(|cell| {
            let mut s = cell.borrow_mut();
            let s = &mut *s;
            match bufs {
                Some(_) => s.reserve([sizes[0], 0, 0, sizes[3], sizes[4]]),
                None => s.reserve(sizes),
            }
            let bufs = bufs.unwrap_or_else(|| BlockBufs::of(&mut s.v, &mut s.m));
            match isa {
                // SAFETY: the weights were packed for a level this CPU has
                // (PackedMatrix::new lowers a higher request to the detected one).
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 => unsafe { block_avx512(&job, s, bufs, part) },
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2Fma => unsafe { block_avx2(&job, s, bufs, part) },
                _ => block(&job, s, bufs, part),
            }
        })
    };
    let Some(mut shared) = shared else {
        (0..g.n * blocks_per_img).into_par_iter().for_each(|blk| {
            let whole = BlockPart {
                blk,
                ics: 0..c,
                ks: 0..kk,
                ocs: 0..o,
            };
            part_on_thread(&whole, None)
        });
        return;
    };
    let SharedBufs { v, m: mb } = &mut *shared;
    grow(v, sizes[1]);
    grow(mb, sizes[2]);
    let bufs = BlockBufs::of(v, mb);
    // Each phase in more pieces than threads, so that a thread the host stalls holds
    // the others up less at the phase's end.
    let pieces = 2 * threads;
    let split = |n: usize| -> Vec<std::ops::Range<usize>> {
        (0..pieces)
            .map(|i| i * n / pieces..(i + 1) * n / pieces)
            .filter(|r| !r.is_empty())
            .collect()
    };
    let (by_ic, by_k, by_oc) = (split(c), split(kk), split(o));
    // The phases run from a worker of the pool (`scope` moves there): called from a
    // thread outside it, each phase's end would wake that thread and the next phase
    // wait for it (about 15 ms of a GRU step's 0.15 s in such wake-ups).
    rayon::scope(|_| {
        for blk in 0..g.n * blocks_per_img {
            // The GEMMs read all of v, the output transform all of m: each phase ends
            // before the next begins.
            let run_part = |ics, ks, ocs| {
                part_on_thread(&BlockPart { blk, ics, ks, ocs }, Some(bufs));
            };
            by_ic
                .par_iter()
                .for_each(|r| run_part(r.clone(), 0..0, 0..0));
            by_k.par_iter()
                .for_each(|r| run_part(0..0, r.clone(), 0..0));
            by_oc
                .par_iter()
                .for_each(|r| run_part(0..0, 0..0, r.clone()));
        }
    });
}

/// The buffers of the blocks a call's threads share (see `run`): one call at a time
/// holds them; a call made while they are held (inside another's parallel work) gives
/// each thread its own blocks instead.
#[derive(Default)]
struct SharedBufs {
    v: Vec<f32>,
    m: Vec<f32>,
}

static SHARED: std::sync::Mutex<SharedBufs> = std::sync::Mutex::new(SharedBufs {
    v: Vec::new(),
    m: Vec::new(),
});

/// The shared buffers, unless a call holds them. A call that panicked while holding them
/// (a bug) leaves them usable: every element a block reads it wrote first.
fn take_shared() -> Option<std::sync::MutexGuard<'static, SharedBufs>> {
    match SHARED.try_lock() {
        Ok(b) => Some(b),
        Err(std::sync::TryLockError::Poisoned(p)) => Some(p.into_inner()),
        Err(std::sync::TryLockError::WouldBlock) => None,
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn block_avx512(job: &Job<'_>, s: &mut Scratch, bufs: BlockBufs, part: &BlockPart) {
    block(job, s, bufs, part)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_avx2(job: &Job<'_>, s: &mut Scratch, bufs: BlockBufs, part: &BlockPart) {
    block(job, s, bufs, part)
}

/// The distance in floats between two tile positions' matrices in a block's transformed
/// input, for matrices of `len` floats: rounded up to an odd number of cache lines. The
/// input transform writes one run to each of the kk matrices per channel; at whole
/// multiples of 4 KiB apart (which `c * panels * pn` nearly always is) all kk runs fell
/// into the same L1 set (and, 64 KiB apart, the same L2 set), more of them than the
/// caches have ways. The products shared between a GRU's zr and q passes
/// ([`Products`]) are laid out the same way: position k's O x tiles matrix at k times
/// this stride of O x tiles, the output transform reading kk runs at once.
pub(crate) fn position_stride(len: usize) -> usize {
    let lines = len.div_ceil(LINE);
    (lines | 1) * LINE
}

/// Where a work block's transformed input v (kk matrices, see [`position_stride`]) and
/// its own products m are, each from its first cache line: a thread's [`Scratch`] for a
/// block it computes alone, the call's [`SHARED`] buffers for a block its threads share.
#[derive(Clone, Copy)]
struct BlockBufs {
    v: SendPtr<f32>,
    v_len: usize,
    m: SendPtr<f32>,
    m_len: usize,
}

impl BlockBufs {
    /// `v` and `m` from their first cache lines.
    fn of(v: &mut [f32], m: &mut [f32]) -> Self {
        let (v_at, m_at) = (line_offset(v), line_offset(m));
        BlockBufs {
            v: SendPtr(v[v_at..].as_mut_ptr()),
            v_len: v.len() - v_at,
            m: SendPtr(m[m_at..].as_mut_ptr()),
            m_len: m.len() - m_at,
        }
    }
}

/// The parts of work block `blk` one call computes: the input transform of channels
/// `ics`, the GEMMs of tile positions `ks`, the output transform of output channels
/// `ocs`. A block one thread computes alone is all three at once; a shared block runs
/// each phase split over its threads, one phase after the other (each output element is
/// still made by the same operations, so the bits do not change).
struct BlockPart {
    blk: usize,
    ics: std::ops::Range<usize>,
    ks: std::ops::Range<usize>,
    ocs: std::ops::Range<usize>,
}

/// One work block, or the part of it `part` names: input transform, kk GEMMs, output
/// transform and store.
#[inline(always)]
fn block(job: &Job<'_>, s: &mut Scratch, bufs: BlockBufs, part: &BlockPart) {
    let blk = part.blk;
    let tile = job.w.tile;
    let isa = job.w.isa();
    let (m, t, kk) = (tile.m(), tile.t(), tile.kk());
    let (c, o, h, wd, tx, pw) = (job.c, job.o, job.h, job.wd, job.tx, job.pw);
    let full_h = job.full_h;
    let img = blk / job.blocks_per_img;
    let (r0, nr) = block_span(blk % job.blocks_per_img, job.blocks_per_img, job.ty);
    let tb = nr * tx;
    // B's panel width for the GEMMs (the whole row at the portable level) and the stride
    // of one tile position's C x tb matrix in v.
    let pn = job.w.u[0].panel_width().unwrap_or(tb);
    let ks = position_stride(c * tb.div_ceil(pn) * pn);
    // The block's own products' row length: whole lines, so the GEMMs' C tiles (whole
    // panels of columns) are stored on line boundaries.
    let ldt = tb.next_multiple_of(LINE);
    // The rows' padding (column 0 and the columns past the image) is zero for every
    // channel: the vertical pass writes columns 1 ..= wd only.
    if !part.ics.is_empty() {
        for buf in s.rows[..t * pw].chunks_exact_mut(pw) {
            buf[0] = 0.0;
            buf[wd + 1..].fill(0.0);
        }
    }
    // Input transform: v[k] (C x tb) in column panels, tile = (tile row - r0) * tx + tile
    // column.
    // The block's input rows (of every channel): y_lo .. y_hi of the map.
    let y_lo = (m * (job.tile0 + r0)).saturating_sub(1);
    let y_hi = (m * (job.tile0 + r0 + nr) + 1).min(full_h);
    for ic in part.ics.clone() {
        let plane = job.x.plane(img, ic, full_h, wd);
        // The next channel's rows are asked for a share per tile row, while this channel
        // is transformed: the vertical pass reads t rows a plane's row apart, a pattern
        // the hardware prefetcher followed too late (its loads were the pass's hottest
        // instructions; AMD EPYC Zen 5).
        let next = (ic + 1 < part.ics.end).then(|| job.x.plane(img, ic + 1, full_h, wd));
        let span = y_hi - y_lo;
        for tr in 0..nr {
            if let Some(next) = &next {
                for y in y_lo + tr * span / nr..y_lo + (tr + 1) * span / nr {
                    let row = next.row(y, wd);
                    crate::isa::prefetch_run(row.as_ptr(), row.len());
                }
            }
            let y0 = (m * (job.tile0 + r0 + tr)) as isize - 1;
            // A loop, not `from_fn` (its closure ran as a call).
            let mut input: [&[f32]; MAX_T] = [&s.zero[..wd]; MAX_T];
            for (dy, row) in input.iter_mut().enumerate().take(t) {
                let yy = y0 + dy as isize;
                if yy >= 0 && yy < full_h as isize {
                    *row = plane.row(yy as usize, wd);
                }
            }
            let rows = &mut s.rows[..t * pw];
            input_rows(isa, tile, &input, rows, pw, wd);
            let rows = &*rows;
            // Horizontal B over each tile's t columns (m*tc .. m*tc + t, padded), written
            // in the GEMM's column panels: tile j of position k at
            // k * ks + (j / pn) * c * pn + ic * pn + j % pn, one run per panel.
            let (vp, vlen) = (bufs.v.get(), bufs.v_len);
            let mut tc0 = 0;
            while tc0 < tx {
                let j0 = tr * tx + tc0;
                let run = (pn - j0 % pn).min(tx - tc0);
                let base = (j0 / pn) * c * pn + ic * pn + j0 % pn;
                for (i, ti) in rows.chunks_exact(pw).enumerate() {
                    let at = |k: usize| k * ks + base;
                    assert!(at(i * t + t - 1) + run <= vlen && m * (tc0 + run - 1) + t <= ti.len());
                    let ti = &ti[m * tc0..];
                    // SAFETY: the t destinations are rows of different tile positions k
                    // (ks >= c * pn >= run apart), each `run` long inside v (asserted above).
                    let dst = |j: usize| unsafe {
                        std::slice::from_raw_parts_mut(vp.add(at(i * t + j)), run)
                    };
                    match tile {
                        Tile::F2 => hz_bt4(isa, ti, [dst(0), dst(1), dst(2), dst(3)], run),
                        Tile::F4 => hz_bt6(
                            isa,
                            ti,
                            [dst(0), dst(1), dst(2), dst(3), dst(4), dst(5)],
                            run,
                        ),
                        Tile::F6 => hz_bt8(
                            isa,
                            job.stream_v,
                            ti,
                            [
                                dst(0),
                                dst(1),
                                dst(2),
                                dst(3),
                                dst(4),
                                dst(5),
                                dst(6),
                                dst(7),
                            ],
                            run,
                        ),
                    }
                }
                tc0 += run;
            }
        }
    }
    // The streamed stores are weakly ordered: they are made visible before the phase
    // ends (the GEMMs of a shared block run on other threads).
    #[cfg(target_arch = "x86_64")]
    if job.stream_v && !part.ics.is_empty() {
        // SAFETY: SSE is part of x86-64.
        unsafe { std::arch::x86_64::_mm_sfence() };
    }
    // kk GEMMs: m[k] (O x tb) = U[k] (O x C) * v[k] (C x tb, in column panels). Shared
    // products ([k][o][tile] over all images, `sty` tile rows per image of which
    // `before` lie above this call's first) hold this block's tiles at columns
    // p_t0 .. p_t0 + tb of each row of p_ld.
    let (sty, before) = match job.products {
        SharedProducts::Accumulate(_, sty, before) => (sty, before),
        SharedProducts::Store(_, _, _, lead) => (lead + job.ty, lead),
        SharedProducts::None => (job.ty, 0),
    };
    let (p_ld, p_t0) = (sty * tx * job.n, (img * sty + before + r0) * tx);
    // Shared products of O rows: position k's matrix from k * p_k (see `position_stride`).
    let p_k = |rows: usize| position_stride(rows * p_ld);
    assert!(part.ks.is_empty() || (kk * ks <= bufs.v_len && kk * o * ldt <= bufs.m_len));
    for (k, uk) in job
        .w
        .u
        .iter()
        .enumerate()
        .take(part.ks.end)
        .skip(part.ks.start)
    {
        let vk = bufs.v.get().cast_const().wrapping_add(k * ks);
        // SAFETY: v[k] holds ceil(tb / pn) panels of C x pn (inside the kk * ks buffer);
        // m[k] is O x tb with rows kk * ldt apart (both inside, asserted above); a shared
        // product buffer holds kk x p_k(O) (checked by the callers) and this block alone
        // touches its columns p_t0 .. p_t0 + tb.
        unsafe {
            match job.products {
                SharedProducts::Accumulate(p, _, _) => {
                    uk.gemm_panel_rows(tb, vk, c, 0, p.get().add(k * p_k(o) + p_t0), p_ld, true)
                }
                // The block's own products as [o][k][tile]: the output transform of one
                // channel then reads one contiguous run of kk * tb floats.
                _ => uk.gemm_panels(tb, vk, bufs.m.get().add(k * ldt), kk * ldt),
            }
            if let SharedProducts::Store(side, row0, p, _) = job.products {
                let o2 = side.u[k].rows();
                side.u[k].gemm_panel_rows(
                    tb,
                    vk,
                    c,
                    row0,
                    p.get().add(k * p_k(o2) + p_t0),
                    p_ld,
                    false,
                );
            }
        }
    }
    // The multiply-adds of the kk GEMMs, and the direct definition's 9 per output of them.
    let rows_depth = job.w.u[0].rows() * job.w.u[0].depth()
        + match job.products {
            SharedProducts::Store(side, _, _, _) => side.u[0].rows() * side.u[0].depth(),
            _ => 0,
        };
    // Counted once per block: by the part with its first GEMM.
    if part.ks.contains(&0) {
        let executed = (kk * rows_depth * tb) as u64;
        crate::counters::winograd(executed, (9 * m * m * rows_depth * tb) as u64);
    }
    // Where the output transform reads m[k]: (base, stride of k, stride of a channel,
    // first column).
    let (mp, k_ld, o_ld, m0) = match job.products {
        SharedProducts::Accumulate(p, _, _) => (p.get() as *const f32, p_k(o), p_ld, p_t0),
        _ => (bufs.m.get().cast_const(), ldt, kk * ldt, 0),
    };
    // Output transform A^T m A, bias, then the m output rows of each tile row are
    // stored. First r = A^T m down the tile (contiguous rows), then Y = r A across
    // with a stride of m.
    for oc in part.ocs.clone() {
        let bv = job.bias.map_or(0.0, |b| b[oc]);
        for tr in 0..nr {
            // SAFETY: tx products of tile row tr for (k, oc), inside m[k] as above; no
            // other block reads or writes them.
            // Filled in a loop, not by `from_fn`, whose closure ran as a call (1.2% of a
            // GRU loop).
            // Where the products of (position k, channel, tile row) start.
            let run_at = |k: usize, oc: usize, tr: usize| k * k_ld + oc * o_ld + m0 + tr * tx;
            let mut ms: [&[f32]; MAX_KK] = [&[]; MAX_KK];
            for (k, mk) in ms.iter_mut().enumerate().take(kk) {
                *mk = unsafe { std::slice::from_raw_parts(mp.add(run_at(k, oc, tr)), tx) };
            }
            // The next (channel, tile row)'s kk runs of products, asked for while this
            // one's are transformed: the vertical pass reads its kk short runs out of
            // order (and in a shared product buffer far apart), which the hardware
            // prefetcher did not follow; the pass had waited on their loads (perf), and
            // the layers ran 3-20% faster with this (AMD EPYC Zen 5, same bits).
            let (next_oc, next_tr) = if tr + 1 < nr {
                (oc, tr + 1)
            } else {
                (oc + 1, 0)
            };
            if next_oc < part.ocs.end {
                for k in 0..kk {
                    crate::isa::prefetch_run(mp.wrapping_add(run_at(k, next_oc, next_tr)), tx);
                }
            }
            let (rs, ys) = s.out.split_at_mut(m * t * tx);
            // rs[a * t + j][tc]: output row a of the tile, tile column j.
            match tile {
                Tile::F2 => {
                    for j in 0..4 {
                        let (top, rest) = rs[j * tx..].split_at_mut(tx);
                        let bot = &mut rest[3 * tx..4 * tx];
                        cols_at4([ms[j], ms[4 + j], ms[8 + j], ms[12 + j]], top, bot, tx);
                    }
                }
                #[cfg(target_arch = "x86_64")]
                Tile::F4 if isa >= Isa::Avx512 && tx >= 16 => {
                    // SAFETY: the level was detected on this CPU.
                    unsafe { outlined::cols_at6_avx512(&ms, rs, tx) }
                }
                #[cfg(target_arch = "x86_64")]
                Tile::F4 if isa >= Isa::Avx2Fma && tx >= 8 => {
                    // SAFETY: the level was detected on this CPU.
                    unsafe { outlined::cols_at6_avx2(&ms, rs, tx) }
                }
                Tile::F4 => {
                    for j in 0..6 {
                        // Named slices of one length, as in input_rows.
                        let (m0, m1, m2) = (&ms[j][..tx], &ms[6 + j][..tx], &ms[12 + j][..tx]);
                        let (m3, m4, m5) =
                            (&ms[18 + j][..tx], &ms[24 + j][..tx], &ms[30 + j][..tx]);
                        // Rows j, 6 + j, 12 + j, 18 + j of rs (disjoint, each tx long).
                        let mut dst = rs.chunks_exact_mut(tx).skip(j).step_by(6);
                        let mut next = || &mut dst.next().unwrap()[..tx];
                        let (r0, r1, r2, r3) = (next(), next(), next(), next());
                        in_spans_of_16!(tx, |lo, len| {
                            let sp = lo..lo + len;
                            let (m0, m1, m2) = (&m0[sp.clone()], &m1[sp.clone()], &m2[sp.clone()]);
                            let (m3, m4, m5) = (&m3[sp.clone()], &m4[sp.clone()], &m5[sp.clone()]);
                            let (r0, r1) = (&mut r0[sp.clone()], &mut r1[sp.clone()]);
                            let (r2, r3) = (&mut r2[sp.clone()], &mut r3[sp]);
                            for tc in 0..len {
                                let r = at6([m0[tc], m1[tc], m2[tc], m3[tc], m4[tc], m5[tc]]);
                                r0[tc] = r[0];
                                r1[tc] = r[1];
                                r2[tc] = r[2];
                                r3[tc] = r[3];
                            }
                        });
                    }
                }
                #[cfg(target_arch = "x86_64")]
                Tile::F6 if isa >= Isa::Avx512 && tx >= 16 => {
                    // SAFETY: the level was detected on this CPU.
                    unsafe { outlined::cols_at8_avx512(&ms, rs, tx) }
                }
                Tile::F6 => {
                    for j in 0..8 {
                        let (m0, m1) = (&ms[j][..tx], &ms[8 + j][..tx]);
                        let (m2, m3) = (&ms[16 + j][..tx], &ms[24 + j][..tx]);
                        let (m4, m5) = (&ms[32 + j][..tx], &ms[40 + j][..tx]);
                        let (m6, m7) = (&ms[48 + j][..tx], &ms[56 + j][..tx]);
                        // Rows j, 8 + j, .., 40 + j of rs (disjoint, each tx long).
                        let mut dst = rs.chunks_exact_mut(tx).skip(j).step_by(8);
                        let mut next = || &mut dst.next().unwrap()[..tx];
                        let (r0, r1, r2) = (next(), next(), next());
                        let (r3, r4, r5) = (next(), next(), next());
                        in_spans_of_16!(tx, |lo, len| {
                            let sp = lo..lo + len;
                            let (m0, m1) = (&m0[sp.clone()], &m1[sp.clone()]);
                            let (m2, m3) = (&m2[sp.clone()], &m3[sp.clone()]);
                            let (m4, m5) = (&m4[sp.clone()], &m5[sp.clone()]);
                            let (m6, m7) = (&m6[sp.clone()], &m7[sp.clone()]);
                            let (r0, r1) = (&mut r0[sp.clone()], &mut r1[sp.clone()]);
                            let (r2, r3) = (&mut r2[sp.clone()], &mut r3[sp.clone()]);
                            let (r4, r5) = (&mut r4[sp.clone()], &mut r5[sp]);
                            for tc in 0..len {
                                let r = at8([
                                    m0[tc], m1[tc], m2[tc], m3[tc], m4[tc], m5[tc], m6[tc], m7[tc],
                                ]);
                                r0[tc] = r[0];
                                r1[tc] = r[1];
                                r2[tc] = r[2];
                                r3[tc] = r[3];
                                r4[tc] = r[4];
                                r5[tc] = r[5];
                            }
                        });
                    }
                }
            }
            // Each output row of the tile row goes straight into the output when the row is
            // whole tiles wide (ReLU fused); otherwise through `ys` and cut to width.
            let rw = m * tx;
            let (oy, whole) = (m * (r0 + tr), wd == rw);
            let base = (img * o + oc) * h * wd;
            for a in 0..m.min(h - oy) {
                let r = |j: usize| &rs[(a * t + j) * tx..(a * t + j + 1) * tx];
                // SAFETY: output row oy + a < h of (img, oc) lies in this block's tile
                // rows, which this block alone writes.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(job.out.get().add(base + (oy + a) * wd), wd)
                };
                let yrow = if whole { &mut *dst } else { &mut ys[..rw] };
                match tile {
                    Tile::F2 => rows_at4(isa, [r(0), r(1), r(2), r(3)], yrow, bv, tx, job.relu),
                    Tile::F4 => rows_at6(isa, std::array::from_fn(r), yrow, bv, tx, job.relu),
                    Tile::F6 => rows_at8(isa, std::array::from_fn(r), yrow, bv, tx, job.relu),
                }
                if !whole {
                    dst.copy_from_slice(&ys[..wd]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values with many mantissa bits, so a changed order of operations shows in the bits.
    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32 - 0.5) * 7.3
            })
            .collect()
    }

    /// The transformed kernels written straight into the packed layout are the bits of
    /// the plain statement (kernel by kernel, then packed by `PackedMatrix::new`), at every
    /// level this CPU runs and for both tiles, with a partial last panel (19 rows) and
    /// zeros of both signs among the weights.
    #[test]
    fn packed_transform_matches_kernel_by_kernel() {
        let (o, c) = (19, 17);
        let mut w = values(o * c * 9, 11);
        for (i, v) in w.iter_mut().enumerate() {
            match i % 23 {
                0 => *v = 0.0,
                1 => *v = -0.0,
                _ => {}
            }
        }
        for isa in Isa::available() {
            for tile in [Tile::F2, Tile::F4, Tile::F6] {
                let kk = tile.kk();
                let mut by_position = vec![0f32; kk * o * c];
                let mut u = [0f32; MAX_KK];
                for j in 0..o * c {
                    transform_kernel(tile, &w[j * 9..(j + 1) * 9], &mut u[..kk]);
                    for k in 0..kk {
                        by_position[k * o * c + j] = u[k];
                    }
                }
                let got = transform_weights_for(tile, isa, &w, o, c);
                assert_eq!(got.u.len(), kk);
                for (k, m) in got.u.iter().enumerate() {
                    let want = PackedMatrix::new(isa, &by_position[k * o * c..][..o * c], o, c);
                    let (a, b) = (m.packed_data(), want.packed_data());
                    assert_eq!(a.len(), b.len(), "{isa:?} {tile:?} k={k}");
                    for (i, (x, y)) in a.iter().zip(b).enumerate() {
                        assert_eq!(x.to_bits(), y.to_bits(), "{isa:?} {tile:?} k={k} at {i}");
                    }
                }
            }
        }
    }

    /// Blocks cover every row once, stay within the tile budget (or are one row), differ
    /// by one row at most, and come in a multiple of the thread count where there are
    /// rows enough.
    #[test]
    fn blocks_are_even_and_bounded() {
        // The 1/16-resolution GRU layer (F4, 24 x 78): two blocks of 3 rows, not 5 + 1.
        assert_eq!(blocks_per_image(6, 20, 112, 1, 2), 2);
        assert_eq!((block_span(0, 2, 6), block_span(1, 2, 6)), ((0, 3), (3, 3)));
        // 1/4 resolution (F4, 96 x 312): one row of 78 tiles per block.
        assert_eq!(blocks_per_image(24, 78, 112, 1, 2), 24);
        // More threads than rows: one row per block.
        assert_eq!(blocks_per_image(3, 10, 256, 1, 8), 3);
        // A batch of images has a block per thread already.
        assert_eq!(blocks_per_image(3, 10, 256, 4, 2), 1);
        // 12 rows of 39 tiles in blocks of at most 160 tiles: 4 blocks, not 3.
        assert_eq!(blocks_per_image(12, 39, 160, 1, 2), 4);
        // Three images of one block each on two threads: two blocks each.
        assert_eq!(blocks_per_image(3, 10, 256, 3, 2), 2);
        for ty in 1..40 {
            for tx in [1, 7, 20, 39, 78, 312] {
                for threads in [1, 2, 16] {
                    let blocks = blocks_per_image(ty, tx, 112, 1, threads);
                    assert!(blocks >= threads.min(ty) && blocks <= ty);
                    assert!(
                        blocks.is_multiple_of(threads) || blocks == ty,
                        "ty {ty} tx {tx}"
                    );
                    let spans: Vec<_> = (0..blocks).map(|b| block_span(b, blocks, ty)).collect();
                    let mut next = 0;
                    for &(r0, nr) in &spans {
                        assert_eq!(r0, next, "ty {ty} tx {tx}");
                        assert!(nr >= 1 && (nr * tx <= 112 || nr == 1));
                        next = r0 + nr;
                    }
                    assert_eq!(next, ty);
                    let most = spans.iter().map(|s| s.1).max().unwrap();
                    let least = spans.iter().map(|s| s.1).min().unwrap();
                    assert!(most - least <= 1 && most <= ty.div_ceil(blocks));
                }
            }
        }
    }

    /// F(6x6)'s horizontal input transform with non-temporal stores (destinations on
    /// cache lines, as v's panels are) gives the bits of the plain one, before, at and
    /// after the first line boundary.
    #[test]
    fn streamed_horizontal_transform_matches_scalar_bits() {
        const STRIDE: usize = 256;
        for isa in Isa::available() {
            for run in [1usize, 15, 16, 17, 32, 33, 47, 64] {
                for skip in [0usize, 1, 5, 15, 16, 17] {
                    let ti = values(6 * run + 107, run as u32 + 3);
                    let mut want: Vec<Vec<f32>> = (0..8).map(|_| vec![f32::NAN; run]).collect();
                    {
                        let [a, b, c, d, e, f, g, h] = &mut want[..] else {
                            unreachable!()
                        };
                        rows_bt8(&ti, [a, b, c, d, e, f, g, h], run);
                    }
                    let mut buf = vec![f32::NAN; 8 * STRIDE + LINE];
                    let base = line_offset(&buf);
                    {
                        let mut rows = buf[base..base + 8 * STRIDE]
                            .chunks_exact_mut(STRIDE)
                            .map(|r| &mut r[skip..skip + run]);
                        let r: [&mut [f32]; 8] = std::array::from_fn(|_| rows.next().unwrap());
                        hz_bt8(isa, true, &ti, r, run);
                    }
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: SSE is part of x86-64.
                    unsafe {
                        std::arch::x86_64::_mm_sfence()
                    };
                    for (j, w) in want.iter().enumerate() {
                        let at = base + j * STRIDE + skip;
                        let got: Vec<u32> = buf[at..at + run].iter().map(|x| x.to_bits()).collect();
                        let w: Vec<u32> = w.iter().map(|x| x.to_bits()).collect();
                        assert_eq!(got, w, "{} run {run} skip {skip} row {j}", isa.name());
                    }
                }
            }
        }
    }

    /// The vector horizontal transforms give the scalar ones' bits, for runs that are
    /// shorter than, equal to and not multiples of the 8-tile group.
    #[test]
    fn horizontal_transforms_match_scalar_bits() {
        // Destinations at every offset in a cache line: the AVX-512 level groups its
        // tiles by where the lines start.
        let rows_at = |n: usize, run: usize, skip: usize| -> Vec<Vec<f32>> {
            (0..n).map(|_| vec![f32::NAN; skip + run]).collect()
        };
        let bits = |v: &[Vec<f32>], skip: usize| -> Vec<u32> {
            v.iter()
                .flat_map(|r| r[skip..].iter().map(|x| x.to_bits()))
                .collect()
        };
        for isa in Isa::available() {
            for run in [0usize, 1, 7, 8, 9, 15, 16, 17, 23, 32, 33, 47] {
                for skip in 0..16 {
                    // The least input the transforms are documented to read.
                    let ti = values(4 * run + 77, run as u32 + 1);
                    let mut want = rows_at(6, run, skip);
                    let mut got = rows_at(6, run, skip);
                    {
                        let [a, b, c, d, e, f] = &mut want[..] else {
                            unreachable!()
                        };
                        let [a, b, c, d, e, f] = [a, b, c, d, e, f].map(|r| &mut r[skip..]);
                        rows_bt6(&ti, [a, b, c, d, e, f], run);
                        let [a, b, c, d, e, f] = &mut got[..] else {
                            unreachable!()
                        };
                        let [a, b, c, d, e, f] = [a, b, c, d, e, f].map(|r| &mut r[skip..]);
                        hz_bt6(isa, &ti, [a, b, c, d, e, f], run);
                    }
                    let at = format!("{} run {run} skip {skip}", isa.name());
                    assert_eq!(bits(&got, skip), bits(&want, skip), "F4 {at}");

                    let ti = values(6 * run + 107, run as u32 + 5);
                    let mut want = rows_at(8, run, skip);
                    let mut got = rows_at(8, run, skip);
                    {
                        let [a, b, c, d, e, f, g, h] = &mut want[..] else {
                            unreachable!()
                        };
                        let r = [a, b, c, d, e, f, g, h].map(|r| &mut r[skip..]);
                        rows_bt8(&ti, r, run);
                        let [a, b, c, d, e, f, g, h] = &mut got[..] else {
                            unreachable!()
                        };
                        let r = [a, b, c, d, e, f, g, h].map(|r| &mut r[skip..]);
                        hz_bt8(isa, false, &ti, r, run);
                    }
                    assert_eq!(bits(&got, skip), bits(&want, skip), "F6 {at}");

                    let ti = values(2 * run + 47, run as u32 + 9);
                    let mut want = rows_at(4, run, skip);
                    let mut got = rows_at(4, run, skip);
                    {
                        let [a, b, c, d] = &mut want[..] else {
                            unreachable!()
                        };
                        let [a, b, c, d] = [a, b, c, d].map(|r| &mut r[skip..]);
                        rows_bt4(&ti, [a, b, c, d], run);
                        let [a, b, c, d] = &mut got[..] else {
                            unreachable!()
                        };
                        let [a, b, c, d] = [a, b, c, d].map(|r| &mut r[skip..]);
                        hz_bt4(isa, &ti, [a, b, c, d], run);
                    }
                    assert_eq!(bits(&got, skip), bits(&want, skip), "F2 {at}");
                }
            }
        }
    }

    /// The same for the horizontal output transforms (bias added, with and without the
    /// fused ReLU: a NaN input passes as relu_f passes it), for tile counts below, at and
    /// past the 8-tile group.
    #[test]
    fn output_transform_matches_scalar_bits() {
        for (isa, relu) in Isa::available()
            .into_iter()
            .flat_map(|isa| [(isa, false), (isa, true)])
        {
            for tx in [1, 7, 8, 9, 15, 16, 17, 23, 31, 32, 78] {
                let mut r: Vec<Vec<f32>> =
                    (0..8).map(|j| values(tx, (tx * 8 + j) as u32)).collect();
                r[2][tx / 2] = f32::NAN;
                let rs: [&[f32]; 6] = std::array::from_fn(|j| &r[j][..]);
                let mut want = vec![f32::NAN; 4 * tx];
                let mut got = vec![f32::NAN; 4 * tx];
                rows_at6(Isa::Portable, rs, &mut want, 0.37, tx, relu);
                rows_at6(isa, rs, &mut got, 0.37, tx, relu);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "F4 {} tx {tx}", isa.name());
                let rs: [&[f32]; 8] = std::array::from_fn(|j| &r[j][..]);
                let (mut want, mut got) = (vec![f32::NAN; 6 * tx], vec![f32::NAN; 6 * tx]);
                rows_at8(Isa::Portable, rs, &mut want, 0.29, tx, relu);
                rows_at8(isa, rs, &mut got, 0.29, tx, relu);
                assert_eq!(bits(&got), bits(&want), "F6 {} tx {tx}", isa.name());
                let rs: [&[f32]; 4] = std::array::from_fn(|j| &r[j][..]);
                let (mut want, mut got) = (vec![f32::NAN; 2 * tx], vec![f32::NAN; 2 * tx]);
                rows_at4(Isa::Portable, rs, &mut want, -0.61, tx, relu);
                rows_at4(isa, rs, &mut got, -0.61, tx, relu);
                assert_eq!(bits(&got), bits(&want), "F2 {} tx {tx}", isa.name());
            }
        }
    }

    /// The SIMD vertical passes (output: F(6x6) and F(4x4) columns of products into the
    /// scratch rows; input: B^T down the input rows) give the scalar definitions' bits at
    /// every level this CPU has (AVX-512: both tiles, AVX2: F(4x4), the tile it runs), for
    /// row lengths of one vector, one past it, and several with a last span moved back
    /// over the one before (a NaN among the values).
    #[test]
    fn vertical_transforms_match_scalar_bits() {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let levels: Vec<Isa> = Isa::available()
            .into_iter()
            .filter(|&l| l >= Isa::Avx2Fma)
            .collect();
        for isa in levels {
            for n in [8, 9, 16, 17, 31, 52, 77] {
                let lanes = if isa >= Isa::Avx512 { 16 } else { 8 };
                if n < lanes {
                    continue;
                }
                let mut runs: Vec<Vec<f32>> =
                    (0..64).map(|k| values(n, (n * 64 + k) as u32)).collect();
                runs[9][n / 2] = f32::NAN;
                let mut ms: [&[f32]; MAX_KK] = [&[]; MAX_KK];
                for (mk, r) in ms.iter_mut().zip(&runs) {
                    *mk = r;
                }
                let name = |what: &str| format!("{what}, {n} columns, {}", isa.name());
                if isa >= Isa::Avx512 {
                    // Output, F(6x6): row 8a + j of rs.
                    let mut rs = vec![f32::NAN; 48 * n];
                    // SAFETY: this CPU has AVX-512F; n >= 16.
                    unsafe { outlined::cols_at8_avx512(&ms, &mut rs, n) };
                    let mut want = vec![f32::NAN; 48 * n];
                    for j in 0..8 {
                        for tc in 0..n {
                            let v = at8(std::array::from_fn(|i| runs[j + 8 * i][tc]));
                            for (a, x) in v.into_iter().enumerate() {
                                want[(8 * a + j) * n + tc] = x;
                            }
                        }
                    }
                    assert_eq!(bits(&rs), bits(&want), "{}", name("F6 output"));
                }
                // Output, F(4x4): row 6a + j.
                let mut rs = vec![f32::NAN; 24 * n];
                // SAFETY: the level is this CPU's; n >= its lanes.
                unsafe {
                    if isa >= Isa::Avx512 {
                        outlined::cols_at6_avx512(&ms, &mut rs, n)
                    } else {
                        outlined::cols_at6_avx2(&ms, &mut rs, n)
                    }
                };
                let mut want = vec![f32::NAN; 24 * n];
                for j in 0..6 {
                    for tc in 0..n {
                        let v = at6(std::array::from_fn(|i| runs[j + 6 * i][tc]));
                        for (a, x) in v.into_iter().enumerate() {
                            want[(6 * a + j) * n + tc] = x;
                        }
                    }
                }
                assert_eq!(bits(&rs), bits(&want), "{}", name("F4 output"));
                // Input: `input_rows` at this level against the portable one.
                let tiles: &[Tile] = if isa >= Isa::Avx512 {
                    &[Tile::F4, Tile::F6]
                } else {
                    &[Tile::F4]
                };
                for &tile in tiles {
                    let t = tile.t();
                    let rows: [&[f32]; MAX_T] = std::array::from_fn(|k| &runs[k][..]);
                    let pw = n + 2;
                    let (mut got, mut want) = (vec![0f32; t * pw], vec![0f32; t * pw]);
                    input_rows(isa, tile, &rows, &mut got, pw, n);
                    input_rows(Isa::Portable, tile, &rows, &mut want, pw, n);
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "{}",
                        name(&format!("{tile:?} input"))
                    );
                }
            }
        }
    }

    /// A block the threads share gives the bits of a block one thread computes alone:
    /// F(6x6) (the tile whose layers share blocks) at every level this CPU has, two
    /// images whose sizes are not whole tiles, in pools of 1 thread (own blocks), 2 and
    /// 3 (shared, the phases in pieces of uneven size) and 2 with the shared buffers held
    /// (each thread its own blocks again), and after a call panicked holding them (they
    /// are used again). A planted wrong split (the GEMM phase's last tile position
    /// dropped) made this fail.
    #[test]
    fn shared_blocks_give_the_bits_of_own_blocks() {
        let (n, c, o, h, wd) = (2, 19, 21, 23, 29);
        let x = values(n * c * h * wd, 5);
        let w = great_tensor::Tensor::new(&[o, c, 3, 3], values(o * c * 9, 6)).unwrap();
        let bias = values(o, 7);
        let g = crate::geom::conv2d_geom_dims(
            &[n, c, h, wd],
            &w,
            Some(&bias),
            &crate::Conv2dParams::new(1, 1),
        )
        .unwrap();
        for isa in Isa::available() {
            let u = transform_weights_for(Tile::F6, isa, w.data(), o, c);
            let conv = || {
                let mut out = vec![f32::NAN; n * o * h * wd];
                winograd_3x3_act(
                    &Parts::new(vec![(&x, c)]),
                    &u,
                    Some(&bias),
                    true,
                    &g,
                    &mut out,
                );
                out.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            };
            let pool = |t: usize| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .unwrap()
            };
            let own = pool(1).install(conv);
            release_shared();
            assert_eq!(pool(2).install(conv), own, "2 threads, {}", isa.name());
            assert!(shared_bytes() > 0, "the 2 threads shared blocks");
            assert_eq!(pool(3).install(conv), own, "3 threads, {}", isa.name());
            let held = SHARED.lock().unwrap_or_else(|p| p.into_inner());
            assert_eq!(pool(2).install(conv), own, "buffers held, {}", isa.name());
            drop(held);
            // A call that panicked holding the buffers leaves them usable.
            let _ = std::thread::spawn(|| {
                let _held = SHARED.lock();
                panic!("a call panicking while it holds the shared buffers");
            })
            .join();
            assert!(SHARED.is_poisoned());
            release_shared();
            assert_eq!(pool(2).install(conv), own, "after a panic, {}", isa.name());
            assert!(shared_bytes() > 0, "shared again after a panic");
        }
    }
}
