//! The update blocks of `updaters.py`: motion encoders, ConvGRUs, heads, and the three
//! multi-level update blocks built from them (GREAT-IGEV's `BasicMultiUpdateBlock`,
//! GREAT-RAFT's `BasicRAFTMultiUpdateBlock`, which is RAFT-Stereo's `BasicMultiUpdateBlock`
//! with other GRU names, GREAT-Selective's `BasicSelectiveMultiUpdateBlock`). All run the
//! same GRU order per iteration (reference README fact 10): gru16(pool2x(net08)),
//! gru08(pool2x(net04), interp(net16)), gru04, head (RAFT-Stereo: gru32, gru16, gru08).

use crate::bands::{self, conv_band, Band, BandRows, Banding, RowConv};
use crate::layers::{Act, Conv2d};
use crate::trace::Trace;
use crate::Result;
use great_kernels::{GruConvs, GruProducts, LeadProducts, WinogradTile};
use great_tensor::ops::{self, Pool2d};
use great_tensor::Tensor;
use great_volume::{
    gru_combine, gru_combine_band, gru_combine_rows, gru_gates, gru_gates_band, gru_gates_rows,
    gru_gates_stacked, selective_mix, selective_mix_band,
};
use great_weights::WeightPath;

/// The memory rules of a GRU loop, for as long as it lives: on start the large buffers
/// kept for reuse are freed (the iterations' tensors are smaller), and while it lives each
/// iteration's freed buffers serve the next (they make the same sizes), unless the plan
/// keeps no spare buffers ([`crate::MemoryPlan::keep_spare_buffers`]) and runs the GRU in
/// bands (the lean plan's banded maps are mid-size buffers, up to 256 MiB of which would
/// stay held): then a band's freed buffers serve the next bands' in a
/// [`great_tensor::BandReuse`] scope (128 MiB at most). On drop the worker threads' kept
/// buffers are freed too, so they do not stay into a batch's next pair.
pub struct GruLoopMemory {
    _reuse: Option<great_tensor::BufferReuse>,
    _bands: Option<great_tensor::BandReuse>,
}

impl GruLoopMemory {
    pub fn start(plan: &crate::MemoryPlan) -> Self {
        great_tensor::release_spare_buffers();
        GruLoopMemory {
            // A GRU loop on whole maps reuses them as under the default plan, also in a
            // lean plan that keeps it whole (raft-stereo-realtime: 17.6 -> 16.9 s at
            // Middlebury-F, the peak unchanged).
            _reuse: (plan.keep_spare_buffers || plan.gru_bands == crate::Banding::Whole)
                .then(great_tensor::BufferReuse::start),
            // A banded GRU loop keeps its bands' buffers for the next bands (they make
            // about the same sizes): without, each band's were fresh pages, 10% of the
            // stage in page clears (Selective-IGEV, Middlebury-F, Zen 5).
            _bands: (!plan.keep_spare_buffers && plan.gru_bands != crate::Banding::Whole)
                .then(|| great_tensor::BandReuse::start(crate::bands::BAND_REUSE_BYTES)),
        }
    }
}

impl Drop for GruLoopMemory {
    fn drop(&mut self) {
        great_kernels::release_thread_buffers();
    }
}

/// `pool2x`: avg_pool2d(3, stride 2, padding 1), count_include_pad.
pub fn pool2x(x: &Tensor) -> Result<Tensor> {
    Ok(ops::avg_pool2d(x, Pool2d::square(3, 2, 1))?)
}

/// `interp`: bilinear, align_corners=True, to `like`'s size.
pub fn interp(x: &Tensor, like: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = like.dims4("interp")?;
    Ok(ops::interpolate_bilinear_ac(x, h, w)?)
}

/// The Winograd tile each family's update block runs its 3x3 layers on (the GRUs, the
/// motion encoder's, the disparity / flow head's first), measured on every golden
/// (docs/numerics.md). F(6x6) for the IGEV family: its error there stays at F(4x4)'s
/// (median 1.0x of it per statistic, 0.67-1.5x; the sampled geometry volume, not the
/// update block, sets it). In the RAFT family F(6x6) for the ConvGRUs (error median
/// 1.00x of F(4x4)'s per statistic, 0.67-1.57x; the worst case 0.51 of its limit against
/// 0.53) and F(4x4) for the motion encoder and the flow head (with them on F(6x6) too
/// the median was 1.17x, up to 2.35x). F(6x6) runs at the AVX-512 level only (F(4x4)
/// below it: [`WinogradTile::running_at`]).
pub struct UpdateTiles;

impl UpdateTiles {
    /// IGEV-Stereo, Selective-IGEV, GREAT-IGEV, GREAT-Selective: the whole update block.
    pub const IGEV: WinogradTile = WinogradTile::F6;
    /// RAFT-Stereo (all three), GREAT-RAFT: the motion encoder and the flow head.
    pub const RAFT: WinogradTile = WinogradTile::F4;
    /// RAFT-Stereo (all three), GREAT-RAFT: the ConvGRUs (every level).
    pub const RAFT_GRUS: WinogradTile = WinogradTile::F6;
}

/// `ConvGRU(c, cin, kernel_size)` (IGEV, RAFT: with context biases cz, cr, cq) and
/// `SelectiveConvGRU` (Selective: the same three convolutions, no context biases in the
/// official code; here its context input's share becomes them, see [`SelectiveGru`]).
pub struct ConvGru {
    gates: Gates,
}

enum Gates {
    /// convz and convr stacked (both read the same [h, x]), and convq.
    Separate { convzr: Conv2d, convq: Conv2d },
    /// The same three on one transform of x for both passes, where they run on 3x3
    /// Winograd (see [`GruConvs`]).
    Shared(GruConvs),
}

/// The z and r gates' context biases as a GRU step reads them.
enum ZrBiases<'a> {
    None,
    /// cz and cr of whole maps (a band's rows read in place, from the step's `row0`).
    Split(&'a Tensor, &'a Tensor),
    /// [cz; cr] of the step's rows alone, stacked on channels as zr is (a 1x1 branch's
    /// biases computed for a band): added in place, and freed once the gates are made.
    Stacked(Tensor),
}

impl ConvGru {
    /// 3x3 gates (`ConvGRU`'s default) on the Winograd tile `tile` (see
    /// [`UpdateTiles`]).
    pub fn load(vb: &WeightPath<'_>, c: usize, cin: usize, tile: WinogradTile) -> Result<Self> {
        Self::load_k(vb, c, cin, 3, tile)
    }

    /// Gates with a `k`x`k` kernel, padding k / 2 (Selective's small branch: k = 1); a
    /// 3x3 kernel's on the Winograd tile `tile`.
    pub fn load_k(
        vb: &WeightPath<'_>,
        c: usize,
        cin: usize,
        k: usize,
        tile: WinogradTile,
    ) -> Result<Self> {
        let (convzr, convq) = Self::load_convs(vb, c, cin, k, tile)?;
        Self::new(convzr, convq)
    }

    /// (convz and convr stacked, convq).
    fn load_convs(
        vb: &WeightPath<'_>,
        c: usize,
        cin: usize,
        k: usize,
        tile: WinogradTile,
    ) -> Result<(Conv2d, Conv2d)> {
        let conv = |n: &str| {
            let conv = Conv2d::square(&vb.pp(n), c + cin, c, k, 1, k / 2, true)?;
            if k == 3 {
                conv.fast_winograd(tile)
            } else {
                Ok(conv)
            }
        };
        Ok((
            Conv2d::stacked(&conv("convz")?, &conv("convr")?)?,
            conv("convq")?,
        ))
    }

    fn new(convzr: Conv2d, convq: Conv2d) -> Result<Self> {
        // h is the first c inputs, c = convq's outputs.
        let c = convq.out_channels();
        let gates = match GruConvs::new(convzr.prepared(), convq.prepared(), c)? {
            Some(shared) => Gates::Shared(shared),
            None => Gates::Separate { convzr, convq },
        };
        Ok(Self { gates })
    }

    /// [`ConvGru::load_k`] with the input channels `at .. at + len` (counted in
    /// [h, inputs]) split off both gates' convolutions: (the GRU on the other inputs, the
    /// two convolutions on those channels alone, with the biases). For an input that is
    /// the same every iteration, the second's outputs are the GRU's context biases: see
    /// [`SelectiveGru::context`].
    fn load_split(
        vb: &WeightPath<'_>,
        c: usize,
        cin: usize,
        k: usize,
        (at, len): (usize, usize),
        tile: WinogradTile,
    ) -> Result<(ConvGru, ConvGru)> {
        let (convzr, convq) = Self::load_convs(vb, c, cin, k, tile)?;
        let (zr, zr_part) = convzr.split_inputs(at, len)?;
        let (q, q_part) = convq.split_inputs(at, len)?;
        // The second reads the split-off channels alone (no h): no shared pass.
        let part = Self {
            gates: Gates::Separate {
                convzr: zr_part,
                convq: q_part,
            },
        };
        Ok((Self::new(zr, q)?, part))
    }

    /// The context biases [cz, cr, cq] of a GRU whose convolutions read only `x` (the
    /// second half of [`ConvGru::load_split`]).
    fn context_biases(&self, x: &Tensor) -> Result<[Tensor; 3]> {
        let (zr, cq) = self.stacked_context_biases(x)?;
        let c = zr.dim(1)? / 2;
        let [cz, cr]: [Tensor; 2] = ops::split(&zr, &[c, c], 1)?
            .try_into()
            .map_err(|_| crate::ModelError::Input("split of z and r".into()))?;
        Ok([cz, cr, cq])
    }

    /// [`ConvGru::context_biases`] with cz and cr left stacked ([cz; cr], cq): no copy
    /// out of the convolution's output.
    fn stacked_context_biases(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let Gates::Separate { convzr, convq } = &self.gates else {
            return Err(crate::ModelError::Input(
                "context biases of a GRU with h among its inputs".into(),
            ));
        };
        Ok((convzr.forward(x)?, convq.forward(x)?))
    }

    /// # Shapes
    /// h `[N, c, H, W]`, ctx = Some([cz, cr, cq]) each `[N, c, H, W]` (None: no context
    /// biases), inputs concatenated on channels to `cin` -> new h
    pub fn forward(
        &self,
        h: &Tensor,
        ctx: Option<&[Tensor]>,
        inputs: &[&Tensor],
    ) -> Result<Tensor> {
        let (czr, cq) = match ctx {
            Some([cz, cr, cq, ..]) => (ZrBiases::Split(cz, cr), Some(cq)),
            Some(other) => {
                return Err(crate::ModelError::Input(format!(
                    "ConvGRU needs 3 context maps (cz, cr, cq), got {}",
                    other.len()
                )))
            }
            None => (ZrBiases::None, None),
        };
        self.forward_with(h, czr, cq, inputs)
    }

    /// [`ConvGru::forward`] with the gate biases as given.
    fn forward_with(
        &self,
        h: &Tensor,
        czr: ZrBiases<'_>,
        cq: Option<&Tensor>,
        inputs: &[&Tensor],
    ) -> Result<Tensor> {
        let (zr, rh, products) = self.zr_pass(h, czr, None, inputs)?;
        let mut q = self.q_pass(&rh, products, inputs)?;
        drop(rh);
        gru_combine(&mut q, &zr, h, cq)?;
        Ok(q)
    }

    /// [`ConvGru::forward`] on a band of rows `row0 ..` of maps `full_h` rows high: `h`
    /// and `inputs` are the band's rows, cz, cr and cq the whole maps (read in place, not
    /// copied; or `czr` stacked for the band's rows alone, and then `cq` too with `row0`
    /// = 0). With `release`, the inputs are dropped (`inputs` left empty) as soon as no
    /// pass reads them (the shared q pass reads x's products, not x). Both convolutions
    /// run on the band's rows with zero padding at its edges; the rows [`ConvGru::band`]
    /// says are exact get the whole map's bits. (A banded finest level streams a GRU on
    /// the shared pass instead: [`ConvGru::forward_stream`].)
    fn forward_rows(
        &self,
        h: &Tensor,
        (czr, cq): (ZrBiases<'_>, &Tensor),
        (row0, full_h): (usize, usize),
        inputs: &mut Vec<Tensor>,
        release: bool,
    ) -> Result<Band> {
        let band = BandRows::input(row0, h.dim(2)?, full_h);
        let exact = self
            .band(&band)
            .ok_or_else(|| {
                crate::ModelError::Input(format!("no exact row of a GRU band from row {row0}"))
            })?
            .exact;
        let parts: Vec<&Tensor> = inputs.iter().collect();
        let (zr, rh, products) = self.zr_pass(h, czr, Some(row0), &parts)?;
        drop(parts);
        if release && products.is_some() {
            inputs.clear();
        }
        let mut q = {
            let parts: Vec<&Tensor> = inputs.iter().collect();
            self.q_pass(&rh, products, &parts)?
        };
        drop(rh);
        if release {
            inputs.clear();
        }
        gru_combine_rows(&mut q, &zr, h, Some(cq), row0)?;
        Ok(Band { t: q, row0, exact })
    }

    /// The tile of the shared pass, where the gates run on it: a banded finest level then
    /// streams this GRU's bands ([`ConvGru::forward_stream`]).
    fn stream_tile(&self) -> Option<usize> {
        match &self.gates {
            Gates::Shared(shared) => Some(RowConv::of_prepared(shared.zr_conv()).tile?),
            Gates::Separate { .. } => None,
        }
    }

    /// One band of a stream of bands down the map (`state` carries what the band above
    /// left): the new hidden state from the first row the band above did not give up to
    /// `q_end` (a multiple of the tile, or the map's bottom), each 3x3 pass on tile rows no
    /// band computed before. `h` and `inputs` hold rows `row0 ..` of maps `full_h` rows
    /// high: from the first new row (the combine reads h there) to one row past the zr
    /// tiles this band adds (one tile row past q's, whose r * h q's last tile reads);
    /// zr reads them from one row above its first tile. The products of x of zr's last
    /// tile row, its rows and r * h's rows that the next band's q reads are handed on.
    /// The whole map's bits (tests/memory_plan.rs).
    #[allow(clippy::too_many_arguments)]
    fn forward_stream(
        &self,
        h: &Tensor,
        (cz, cr, cq): (&Tensor, &Tensor, &Tensor),
        (row0, full_h): (usize, usize),
        inputs: &mut Vec<Tensor>,
        q_end: usize,
        state: &mut GruStream,
    ) -> Result<Band> {
        let (Gates::Shared(shared), Some(m)) = (&self.gates, self.stream_tile()) else {
            return Err(crate::ModelError::Input(
                "a streamed GRU off the shared pass".into(),
            ));
        };
        let tiles = full_h.div_ceil(m);
        let (q0, z0) = (state.q_next, state.zr_next);
        let q1 = q_end.div_ceil(m).min(tiles);
        let z1 = (q1 + 1).min(tiles);
        if row0 != m * q0 || q1 <= q0 || z1 <= z0 {
            return Err(crate::ModelError::Input(format!(
                "a GRU band from row {row0} to {q_end} after tile rows {q0} / {z0} of {tiles}"
            )));
        }
        // zr's new tile rows [z0, z1), read from one row above them.
        let (mut zr, zr_row0, products) = {
            let parts: Vec<(&Tensor, usize)> = std::iter::once(h)
                .chain(inputs.iter())
                .map(|t| (t, row0))
                .collect();
            let usable = ((m * z0).saturating_sub(1), full_h);
            shared.zr_rows(&parts, usable, full_h, state.lead.as_ref())?
        };
        inputs.clear();
        let zr_rows = (zr_row0, zr_row0 + zr.dim(2)?);
        if zr_rows != (m * z0, (m * z1).min(full_h)) {
            return Err(crate::ModelError::Input(format!(
                "a streamed zr pass on rows {zr_rows:?}, not tile rows {z0}..{z1}"
            )));
        }
        let rh = gru_gates_band(&mut zr, Some((cz, cr)), zr_row0, (h, row0))?;
        // What the next band's passes read of this one's rows (none at the bottom).
        let lead = (z1 > q1).then(|| products.last_rows(z1 - q1)).transpose()?;
        let rh_pieces = tail_then(&state.rh_tail, (&rh, zr_row0));
        let (mut q, q_row0) = shared.q_rows(&rh_pieces, products)?;
        let q_rows = (q_row0, q_row0 + q.dim(2)?);
        if q_rows != (m * q0, (m * q1).min(full_h)) {
            return Err(crate::ModelError::Input(format!(
                "a streamed q pass on rows {q_rows:?}, not tile rows {q0}..{q1}"
            )));
        }
        // z of q's first rows is the band above's (its zr rows past its q), then this
        // band's.
        let split = zr_row0.clamp(q_rows.0, q_rows.1);
        if let Some((zt, zt0)) = &state.zr_tail {
            gru_combine_band(
                &mut q,
                q_row0,
                (q_rows.0, split),
                (zt, *zt0),
                (h, row0),
                Some(cq),
            )?;
        } else if split > q_rows.0 {
            return Err(crate::ModelError::Input(
                "z of a band's first rows was not kept".into(),
            ));
        }
        gru_combine_band(
            &mut q,
            q_row0,
            (split, q_rows.1),
            (&zr, zr_row0),
            (h, row0),
            Some(cq),
        )?;
        // Hand on zr's rows past q (z for the next combine) and r * h from one row above.
        let zr_end = zr_rows.1;
        let zr_pieces = tail_then(&state.zr_tail, (&zr, zr_row0));
        let zr_tail = (z1 > q1)
            .then(|| gather_pieces(&zr_pieces, (q_rows.1, zr_end)))
            .transpose()?;
        let rh_tail = (z1 > q1)
            .then(|| gather_pieces(&rh_pieces, (q_rows.1 - 1, zr_end)))
            .transpose()?;
        drop(zr_pieces);
        drop(rh_pieces);
        *state = GruStream {
            q_next: q1,
            zr_next: z1,
            lead,
            zr_tail: zr_tail.map(|t| (t, q_rows.1)),
            rh_tail: rh_tail.map(|t| (t, q_rows.1 - 1)),
        };
        Band::exact(q, q_row0)
    }

    /// The zr pass: zr of [h, x] with the gates applied in place (context rows from `row0`
    /// of whole context maps when `row0` is given, else of maps of h's size), r * h, and
    /// the shared pass's products of x for [`ConvGru::q_pass`].
    fn zr_pass(
        &self,
        h: &Tensor,
        czr: ZrBiases<'_>,
        row0: Option<usize>,
        inputs: &[&Tensor],
    ) -> Result<(Tensor, Tensor, Option<GruProducts>)> {
        // [h, x] and [r * h, x] are fed as channel blocks: the convolutions read them
        // in place instead of from concatenated copies.
        let hx: Vec<&Tensor> = std::iter::once(h).chain(inputs.iter().copied()).collect();
        let (mut zr, products) = match &self.gates {
            Gates::Separate { convzr, .. } => (convzr.forward_cat(&hx)?, None),
            Gates::Shared(shared) => {
                let (zr, products) = shared.zr(&hx)?;
                (zr, Some(products))
            }
        };
        let rh = match (czr, row0) {
            (ZrBiases::Stacked(czr), _) => gru_gates_stacked(&mut zr, &czr, h)?,
            (ZrBiases::Split(cz, cr), None) => gru_gates(&mut zr, Some((cz, cr)), h)?,
            (ZrBiases::Split(cz, cr), Some(row0)) => {
                gru_gates_rows(&mut zr, Some((cz, cr)), row0, h)?
            }
            (ZrBiases::None, None) => gru_gates(&mut zr, None, h)?,
            (ZrBiases::None, Some(row0)) => gru_gates_rows(&mut zr, None, row0, h)?,
        };
        Ok((zr, rh, products))
    }

    /// q of [r * h, x] (before its tanh): from the zr pass's products of x on the shared
    /// pass, else from `inputs` (x's blocks).
    fn q_pass(
        &self,
        rh: &Tensor,
        products: Option<GruProducts>,
        inputs: &[&Tensor],
    ) -> Result<Tensor> {
        match (&self.gates, products) {
            (Gates::Shared(shared), Some(products)) => Ok(shared.q(rh, products)?),
            (Gates::Separate { convq, .. }, _) => {
                let rhx: Vec<&Tensor> = std::iter::once(rh).chain(inputs.iter().copied()).collect();
                convq.forward_cat(&rhx)
            }
            (Gates::Shared(_), None) => Err(crate::ModelError::Input(
                "the shared q pass needs the zr pass's products".into(),
            )),
        }
    }

    /// The band of the new hidden state a band of its inputs (h, x and the context rows,
    /// all on the rows of `r`) gives: zr, then q of [r * h, x] (r * h is exact where zr
    /// is), then the elementwise update. On the shared pass both convolutions run on zr's
    /// path and tile.
    fn band(&self, r: &BandRows) -> Option<BandRows> {
        let (zr_conv, q_conv) = match &self.gates {
            Gates::Separate { convzr, convq } => (RowConv::of(convzr), RowConv::of(convq)),
            Gates::Shared(shared) => {
                let g = RowConv::of_prepared(shared.zr_conv());
                (g, g)
            }
        };
        let zr = r.conv(zr_conv)?;
        zr.conv(q_conv)?.meet(&zr)
    }
}

/// `SelectiveGRU(c, cin)`: a 1x1 `SelectiveConvGRU` and a 3x3 one on the same input,
/// blended per pixel by the context's spatial attention:
/// `h = small(h, x) * attn + large(h, x) * (1 - attn)`.
///
/// x starts with the level's context map, which is the same in every iteration: its
/// share of the six convolutions (a quarter to a third of their work) is computed once
/// per pair by [`SelectiveGru::context`] and enters each iteration as the gates' context
/// biases, which is what IGEV's ConvGRU does with its context (conv(cat(h, inp, y)) =
/// conv_h,y(h, y) + conv_inp(inp); the same sums, in another order).
pub struct SelectiveGru {
    small_gru: ConvGru,
    large_gru: ConvGru,
    /// The two branches' convolutions on the context channels alone.
    small_ctx: ConvGru,
    large_ctx: ConvGru,
}

/// One level's context biases for both branches of a [`SelectiveGru`].
pub struct SelectiveContext {
    small: SmallBiases,
    large: [Tensor; 3],
}

/// The 1x1 branch's context biases: held, or computed at each use from the context map
/// (the lean plan: three maps of c channels become one, for a 1x1 conv of the context
/// per iteration, about 2% of the iteration's work; the same per-pixel dot products, so
/// the same bits).
enum SmallBiases {
    Held([Tensor; 3]),
    FromContext(Tensor),
}

impl SelectiveGru {
    /// `ctx_channels`: the context map's channels, the first of the `cin` inputs; the 3x3
    /// branch on the Winograd tile `tile`.
    pub fn load(
        vb: &WeightPath<'_>,
        c: usize,
        cin: usize,
        ctx_channels: usize,
        tile: WinogradTile,
    ) -> Result<Self> {
        let ctx = (c, ctx_channels);
        let (small_gru, small_ctx) =
            ConvGru::load_split(&vb.pp("small_gru"), c, cin, 1, ctx, tile)?;
        let (large_gru, large_ctx) =
            ConvGru::load_split(&vb.pp("large_gru"), c, cin, 3, ctx, tile)?;
        Ok(Self {
            small_gru,
            large_gru,
            small_ctx,
            large_ctx,
        })
    }

    /// The context map's share of both branches' gates.
    ///
    /// # Shapes
    /// inp `[N, ctx_channels, H, W]` -> three `[N, c, H, W]` maps per branch (the 1x1
    /// branch's: the context map itself with `small_per_use`)
    ///
    /// With `small_per_use`, the 1x1 branch's biases are not stored: the context map is
    /// kept instead and they are computed where they are used (a band's rows at a time on
    /// a banded finest level).
    pub fn context(&self, inp: Tensor, small_per_use: bool) -> Result<SelectiveContext> {
        let large = self.large_ctx.context_biases(&inp)?;
        let small = if small_per_use {
            SmallBiases::FromContext(inp)
        } else {
            SmallBiases::Held(self.small_ctx.context_biases(&inp)?)
        };
        Ok(SelectiveContext { small, large })
    }

    /// The 1x1 branch on the whole maps `h` and `inputs`: on the held biases, or on the
    /// ones computed now from the context map ([`SelectiveGru::small_rows`]).
    fn small_whole(
        &self,
        ctx: &SelectiveContext,
        h: &Tensor,
        inputs: &[&Tensor],
    ) -> Result<Tensor> {
        match &ctx.small {
            SmallBiases::Held(b) => self.small_gru.forward(h, Some(b), inputs),
            SmallBiases::FromContext(inp) => {
                let (czr, cq) = self.small_ctx.stacked_context_biases(inp)?;
                self.small_gru
                    .forward_with(h, ZrBiases::Stacked(czr), Some(&cq), inputs)
            }
        }
    }

    /// The 1x1 branch on a band of rows `rows` of the maps (`h` and `inputs` those rows):
    /// on the held biases (read in place), or on the ones computed now from the context
    /// map's rows, left stacked as the gates are (no copies out of the convolution's
    /// output) and freed once the gates are made.
    fn small_rows(
        &self,
        ctx: &SelectiveContext,
        h: &Tensor,
        (rows, full_h): ((usize, usize), usize),
        inputs: &mut Vec<Tensor>,
    ) -> Result<Band> {
        let gru = &self.small_gru;
        match &ctx.small {
            SmallBiases::Held([cz, cr, cq]) => gru.forward_rows(
                h,
                (ZrBiases::Split(cz, cr), cq),
                (rows.0, full_h),
                inputs,
                false,
            ),
            SmallBiases::FromContext(inp) => {
                let (czr, cq) = self
                    .small_ctx
                    .stacked_context_biases(&rows_of(inp, rows)?)?;
                // The biases are the band's rows: the 1x1 gates read them from row 0.
                let band = gru.forward_rows(
                    h,
                    (ZrBiases::Stacked(czr), &cq),
                    (0, rows.1 - rows.0),
                    inputs,
                    false,
                )?;
                Ok(Band {
                    t: band.t,
                    row0: rows.0,
                    exact: rows,
                })
            }
        }
    }

    /// # Shapes
    /// attn `[N, 1, H, W]`, h `[N, c, H, W]`, `ctx` from [`SelectiveGru::context`], the
    /// other inputs (after the context map) concatenated to `cin - ctx_channels` -> new h
    pub fn forward(
        &self,
        attn: &Tensor,
        h: &Tensor,
        ctx: &SelectiveContext,
        inputs: &[&Tensor],
    ) -> Result<Tensor> {
        self.forward_traced(attn, h, ctx, inputs, &mut Trace::off(), "")
    }

    /// The band of the new hidden state a band of its inputs gives: both branches' (the
    /// 1x1 one keeps every row), blended per pixel.
    fn band(&self, r: &BandRows) -> Option<BandRows> {
        self.small_gru.band(r)?.meet(&self.large_gru.band(r)?)
    }

    /// [`SelectiveGru::forward`] on a band of rows `row0 ..` of the maps (see
    /// [`ConvGru::forward_rows`]): `attn` and `ctx` whole, `h` and `inputs` the band's
    /// rows; the inputs are dropped once the large branch no longer reads them.
    fn forward_rows(
        &self,
        attn: &Tensor,
        h: &Tensor,
        ctx: &SelectiveContext,
        row0: usize,
        mut inputs: Vec<Tensor>,
    ) -> Result<Band> {
        let full_h = attn.dim(2)?;
        let rows = (row0, row0 + h.dim(2)?);
        let small = self.small_rows(ctx, h, (rows, full_h), &mut inputs)?;
        let [cz, cr, cq] = &ctx.large;
        let mut large = self.large_gru.forward_rows(
            h,
            (ZrBiases::Split(cz, cr), cq),
            (row0, full_h),
            &mut inputs,
            true,
        )?;
        // The blend into the 3x3 branch's band, reading the 1x1 one's in place, on the
        // rows exact in both.
        let exact = (
            large.exact.0.max(small.exact.0),
            large.exact.1.min(small.exact.1),
        );
        selective_mix_band(small.part(), &mut large.t, large.row0, attn)?;
        large.exact = exact;
        Ok(large)
    }

    /// One band of a stream down the map ([`ConvGru::forward_stream`]): the 1x1 branch on
    /// the band's rows, the 3x3 one streamed, the blend on the 3x3 one's rows.
    fn forward_stream(
        &self,
        attn: &Tensor,
        h: &Tensor,
        ctx: &SelectiveContext,
        band: &FineBand,
        mut inputs: Vec<Tensor>,
        state: &mut GruStream,
    ) -> Result<Band> {
        let full_h = attn.dim(2)?;
        let rows = (band.gru.0, band.gru.0 + h.dim(2)?);
        let small = self.small_rows(ctx, h, (rows, full_h), &mut inputs)?;
        let [cz, cr, cq] = &ctx.large;
        let mut large = self.large_gru.forward_stream(
            h,
            (cz, cr, cq),
            (rows.0, full_h),
            &mut inputs,
            band.new_h.1,
            state,
        )?;
        selective_mix_band(small.part(), &mut large.t, large.row0, attn)?;
        Ok(large)
    }

    /// [`SelectiveGru::forward`], recording both branches before the blend as
    /// `{name}.small_gru` and `{name}.large_gru`.
    pub fn forward_traced(
        &self,
        attn: &Tensor,
        h: &Tensor,
        ctx: &SelectiveContext,
        inputs: &[&Tensor],
        trace: &mut Trace,
        name: &str,
    ) -> Result<Tensor> {
        let mut small = self.small_whole(ctx, h, inputs)?;
        let large = self.large_gru.forward(h, Some(&ctx.large), inputs)?;
        trace.put(format!("{name}.small_gru"), &small);
        trace.put(format!("{name}.large_gru"), &large);
        selective_mix(&mut small, &large, attn)?;
        Ok(small)
    }
}

/// `BasicMotionEncoder` (IGEV), `SelectiveMotionEncoder` (Selective; the same modules and
/// keys) and `RAFTMotionEncoder` (RAFT: `convf1` / `convf2` read the 2-channel flow):
/// lookup features and disparity (or flow) -> 128 motion channels (features + disp/flow).
pub struct BasicMotionEncoder {
    convc1: Conv2d,
    convc2: Conv2d,
    /// `convd1` (`convf1` in RAFT's encoder).
    convd1: Conv2d,
    /// `convd2` (`convf2` in RAFT's encoder).
    convd2: Conv2d,
    conv: Conv2d,
    /// RAFT: `convd1` reads the flow's x channel alone (see [`BasicMotionEncoder::load_raft`]).
    flow_x_only: bool,
}

impl BasicMotionEncoder {
    /// IGEV / Selective: `cv_channels` lookup features, 1-channel disparity; the 3x3
    /// layers on the Winograd tile `tile`.
    pub fn load(vb: &WeightPath<'_>, cv_channels: usize, tile: WinogradTile) -> Result<Self> {
        Self::load_named(vb, cv_channels, ("convd1", "convd2"), 1, tile)
    }

    /// RAFT: `cv_channels` lookup features, 2-channel flow (`convf1`, `convf2`).
    ///
    /// The flow's y channel is exactly 0 in stereo (delta_flow[:, 1] is zeroed every
    /// iteration), so `convf1` keeps only its x-channel weights: the products it drops are
    /// all zeros, which leave each sum's bits as they are, and the 7x7 layer does half
    /// the work.
    pub fn load_raft(vb: &WeightPath<'_>, cv_channels: usize) -> Result<Self> {
        let tile = UpdateTiles::RAFT;
        let mut enc = Self::load_named(vb, cv_channels, ("convf1", "convf2"), 2, tile)?;
        enc.convd1 = enc.convd1.split_inputs(0, 1)?.1;
        enc.flow_x_only = true;
        Ok(enc)
    }

    fn load_named(
        vb: &WeightPath<'_>,
        cv_channels: usize,
        (d1, d2): (&str, &str),
        flow: usize,
        tile: WinogradTile,
    ) -> Result<Self> {
        let c3 = |name: &str, cin: usize, cout: usize| {
            Conv2d::square(&vb.pp(name), cin, cout, 3, 1, 1, true)?.fast_winograd(tile)
        };
        Ok(Self {
            convc1: Conv2d::square(&vb.pp("convc1"), cv_channels, 64, 1, 1, 0, true)?,
            convc2: c3("convc2", 64, 64)?,
            convd1: Conv2d::square(&vb.pp(d1), flow, 64, 7, 1, 3, true)?,
            convd2: c3(d2, 64, 64)?,
            conv: c3("conv", 128, 128 - flow)?,
            flow_x_only: false,
        })
    }

    /// The band of [`BasicMotionEncoder::features`] that a band of its inputs (disp and cv
    /// on the rows of `r`) gives.
    fn band(&self, r: &BandRows) -> Option<BandRows> {
        let of = RowConv::windowed;
        let c = r.conv(of(&self.convc1))?.conv(of(&self.convc2))?;
        let d = r.conv(of(&self.convd1))?.conv(of(&self.convd2))?;
        c.meet(&d)?.conv(of(&self.conv))
    }

    /// [`BasicMotionEncoder::features`] on a band: `disp` and `cv` hold rows `row0 ..` of
    /// maps `full_h` rows high; the rows [`BasicMotionEncoder::band`] gives are exact,
    /// the Winograd layers computed on their windows (`bands::conv_band`).
    fn features_band(
        &self,
        disp: &Tensor,
        cv: &Tensor,
        row0: usize,
        full_h: usize,
    ) -> Result<Band> {
        let rows = (row0, row0 + cv.dim(2)?);
        let c1 = Band::exact(self.convc1.forward_act(cv, Act::Relu)?, row0)?;
        let c2 = conv_band(&self.convc2, &[c1.part()], c1.exact, full_h, Act::Relu)?;
        drop(c1);
        let flow_x;
        let d_in = if self.flow_x_only {
            flow_x = ops::narrow(disp, 1, 0, 1)?;
            &flow_x
        } else {
            disp
        };
        let d1 = conv_band(&self.convd1, &[(d_in, row0)], rows, full_h, Act::Relu)?;
        let d2 = conv_band(&self.convd2, &[d1.part()], d1.exact, full_h, Act::Relu)?;
        drop(d1);
        let usable = (c2.exact.0.max(d2.exact.0), c2.exact.1.min(d2.exact.1));
        conv_band(
            &self.conv,
            &[c2.part(), d2.part()],
            usable,
            full_h,
            Act::Relu,
        )
    }

    /// # Shapes
    /// disp `[N, F, H, W]` (F = 1 disparity, 2 flow), cv `[N, cv_channels, H, W]` ->
    /// `[N, 128, H, W]`
    pub fn forward(&self, disp: &Tensor, cv: &Tensor) -> Result<Tensor> {
        Ok(ops::cat(&[&self.features(disp, cv)?, disp], 1)?)
    }

    /// The 128 - F channels before `disp` is appended: the caller passes (these, disp) as
    /// channel blocks to the GRU instead of concatenating them. For RAFT, `disp` is the
    /// 2-channel flow whose y channel is 0.
    pub fn features(&self, disp: &Tensor, cv: &Tensor) -> Result<Tensor> {
        let c = self.convc1.forward_act(cv, Act::Relu)?;
        let c = self.convc2.forward_act(&c, Act::Relu)?;
        let d = if self.flow_x_only {
            self.convd1
                .forward_act(&ops::narrow(disp, 1, 0, 1)?, Act::Relu)?
        } else {
            self.convd1.forward_act(disp, Act::Relu)?
        };
        let d = self.convd2.forward_act(&d, Act::Relu)?;
        self.conv.forward_cat_act(&[&c, &d], Act::Relu)
    }
}

/// `DispHead` / `FlowHead`: conv 3x3 -> ReLU -> conv 3x3 to `out` channels (1 / 2).
pub struct DispHead {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl DispHead {
    /// conv1 on the Winograd tile `tile`.
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        hidden: usize,
        out: usize,
        tile: WinogradTile,
    ) -> Result<Self> {
        let conv1 = Conv2d::square(&vb.pp("conv1"), cin, hidden, 3, 1, 1, true)?;
        Ok(Self {
            conv1: conv1.fast_winograd(tile)?,
            conv2: Conv2d::square(&vb.pp("conv2"), hidden, out, 3, 1, 1, true)?,
        })
    }

    /// # Shapes
    /// `[N, cin, H, W] -> [N, out, H, W]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv2.forward(&self.hidden(x)?)
    }

    /// `relu(conv1(x))`, the input of conv2.
    fn hidden(&self, x: &Tensor) -> Result<Tensor> {
        self.conv1.forward_act(x, Act::Relu)
    }

    /// The band of [`DispHead::forward`] a band of its input gives.
    fn band(&self, r: &BandRows) -> Option<BandRows> {
        r.conv(RowConv::windowed(&self.conv1))?
            .conv(RowConv::windowed(&self.conv2))
    }

    /// [`DispHead::forward`] on a band: `x` holds rows `row0 ..` of a map `full_h` rows
    /// high; the rows [`DispHead::band`] gives are exact.
    fn forward_band(&self, x: &Tensor, row0: usize, full_h: usize) -> Result<Band> {
        let all = (row0, row0 + x.dim(2)?);
        let hidden = conv_band(&self.conv1, &[(x, row0)], all, full_h, Act::Relu)?;
        conv_band(
            &self.conv2,
            &[hidden.part()],
            hidden.exact,
            full_h,
            Act::None,
        )
    }

    /// This head with conv2's output channel 0 alone, and conv2's channel 1 apart.
    fn split_first_output(self) -> Result<(DispHead, Conv2d)> {
        let first = self.conv2.output_channels(0, 1)?;
        let second = self.conv2.output_channels(1, 1)?;
        Ok((
            DispHead {
                conv1: self.conv1,
                conv2: first,
            },
            second,
        ))
    }
}

/// GREAT-Stereo's GRU names, finest first (after their resolution with n_downsample 2).
pub const GREAT_GRUS: [&str; 3] = ["gru04", "gru08", "gru16"];
/// RAFT-Stereo's names of the same GRUs (after 1/8, its resolution with n_downsample 3).
pub const RAFT_STEREO_GRUS: [&str; 3] = ["gru08", "gru16", "gru32"];

/// Band starts are kept on this grid: a multiple of both Winograd tiles (4 and 2 rows), so
/// that a band's tiles are the whole map's (see [`crate::bands`]).
const TILE_GRID: usize = 4;

/// The finest level's parts run their Winograd layers on the bands' windows
/// ([`bands::conv_band`]), which start anywhere: their input rows are searched row by
/// row (a layer off that path still needs the tile grid, which the search finds).
const WINDOW_GRID: usize = 1;

/// One band of the finest GRU level's update in row bands
/// ([`crate::MemoryPlan::gru_bands`]): the rows of the new hidden state and of the head's
/// output it gives, and the rows each part of the update is computed on, halos included
/// (their rows are computed and dropped: the recompute that buys the smaller maps).
/// Bands run top down and hand the next band the rows it shares with them (new hidden
/// state below their output, motion features below their GRU's input top), so each part
/// computes only the rows the band above did not: the halo recompute is each part's own,
/// not the sum of the parts' downstream of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FineBand {
    /// The output rows `[a, b)`; the bands' outputs tile the map in order.
    pub out: (usize, usize),
    /// The head's input rows (of the new hidden state).
    pub head: (usize, usize),
    /// The rows of the new hidden state this band's GRU computes: the head's rows the
    /// band above did not (empty where it did them all).
    pub new_h: (usize, usize),
    /// The ConvGRU's input rows for `new_h` (of the hidden state, its context, the motion
    /// features and the upsampled coarser hidden state).
    pub gru: (usize, usize),
    /// The motion features this band's encoder computes: the GRU's input rows the band
    /// above did not.
    pub features: (usize, usize),
    /// The motion encoder's input rows for `features` (of the lookup and the disparity).
    pub motion: (usize, usize),
}

/// Output rows of `ceil(h / rows)` bands of about equal height over a map `h` rows high
/// (whole with one band). The inner edges lie one row past the tile grid: the halo of a
/// band's top edge on the grid is a whole Winograd tile deeper (the first exact F(4x4)
/// output tile starts a tile below it), and its bottom edge does no better there: the
/// head's halo is 5 + 4 rows per inner edge instead of 8 + 5 (IGEV-Stereo's update block;
/// the GRU's and the motion encoder's, 17 and 20 rows of the rows the band above hands
/// down, do not depend on the offset).
fn band_outputs(h: usize, rows: usize) -> Vec<(usize, usize)> {
    let count = h.div_ceil(rows.max(1)).max(1);
    let mut edges = vec![0];
    for i in 1..count {
        let x = i * h / count / TILE_GRID * TILE_GRID + 1;
        if x > edges[edges.len() - 1] && x < h {
            edges.push(x);
        }
    }
    edges.push(h);
    edges.windows(2).map(|e| (e[0], e[1])).collect()
}

/// The bands of the finest level's update (motion encoder, GRU, head) at a level `h` rows
/// high under `banding`: each part's rows are the fewest whose exact output rows cover
/// what the next part reads, from the head's output rows back. Empty where the update
/// runs whole (whole banding, a single band, or rows that do not line up).
///
/// With `stream` (the GRU's shared-pass tile, [`ConvGru::forward_stream`]) the GRU's
/// bands are a stream: each gives the new hidden state from where the band above's ended
/// to the head's last row rounded up to the tile (all of the bottom rows once fewer than a
/// tile would be left), on inputs from that first row to one row past the next tile row,
/// which its zr pass adds for the band below's first q tiles.
fn fine_bands(
    encoder: &BasicMotionEncoder,
    gru: impl Fn(&BandRows) -> Option<BandRows>,
    head: &DispHead,
    h: usize,
    banding: Banding,
    stream: Option<usize>,
) -> Vec<FineBand> {
    let Banding::Rows(rows) = banding else {
        return Vec::new();
    };
    let outs = band_outputs(h, rows);
    if outs.len() < 2 {
        return Vec::new();
    }
    // Each band's part starts where the band above's ended (`after`): the rows above
    // come from that band, which must not start below this band's first row (bands
    // move down the map; else the update runs whole).
    let after = |(lo, hi): (usize, usize), above: Option<(usize, usize)>| match above {
        Some((a0, _)) if a0 > lo => None,
        Some((_, a1)) => Some((a1.clamp(lo, hi), hi)),
        None => Some((lo, hi)),
    };
    let mut planned: Vec<FineBand> = Vec::with_capacity(outs.len());
    // The stream's new hidden state so far.
    let mut streamed = 0;
    for out in outs {
        let above = planned.last();
        let Some(head_rows) = bands::input_rows_for(|r| head.band(r), out, h, WINDOW_GRID) else {
            return Vec::new();
        };
        let new_h = match stream {
            Some(m) if head_rows.1 > streamed => {
                let end = head_rows.1.div_ceil(m) * m;
                // Where the next tile row's zr inputs would reach the bottom, the stream
                // ends here (zr's tiles there read the map's own padding).
                let end = if end + m + 1 >= h { h } else { end };
                (streamed, end)
            }
            Some(_) => (streamed, streamed),
            None => match after(head_rows, above.map(|b| b.head)) {
                Some(new_h) => new_h,
                None => return Vec::new(),
            },
        };
        let (gru_rows, features, motion) = if new_h.0 == new_h.1 {
            (new_h, new_h, new_h)
        } else {
            let gru_rows = match stream {
                Some(m) if new_h.1 < h => Some((new_h.0, (new_h.1 + m + 1).min(h))),
                Some(_) => Some(new_h),
                None => bands::input_rows_for(&gru, new_h, h, WINDOW_GRID),
            };
            let Some(gru_rows) = gru_rows else {
                return Vec::new();
            };
            streamed = new_h.1;
            let above_gru = planned.iter().rev().map(|b| b.gru).find(|g| g.0 < g.1);
            let Some(features) = after(gru_rows, above_gru) else {
                return Vec::new();
            };
            let motion = if features.0 == features.1 {
                features
            } else {
                match bands::input_rows_for(|r| encoder.band(r), features, h, WINDOW_GRID) {
                    Some(m) => m,
                    None => return Vec::new(),
                }
            };
            (gru_rows, features, motion)
        };
        planned.push(FineBand {
            out,
            head: head_rows,
            new_h,
            gru: gru_rows,
            features,
            motion,
        });
    }
    planned
}

/// Rows `[r0, r1)` of `t` `[N, C, H, W]`.
fn rows_of(t: &Tensor, (r0, r1): (usize, usize)) -> Result<Tensor> {
    Ok(ops::narrow(t, 2, r0, r1 - r0)?)
}

/// An iteration's correlation lookup for the update block: the whole map's, or computed
/// band by band for the rows a banded finest level reads (the lean plan: the lookup's
/// map, 162 channels at 1/4 resolution for the IGEV family, 232 MiB at Middlebury-F,
/// is then never whole). Each pixel's lookup reads that pixel's disparity alone, so a
/// band's rows are the whole lookup's bits.
pub enum Lookup<'a> {
    Whole(Tensor),
    /// `rows(r0, r1)`: rows `[r0, r1)` of the lookup of a map `h` rows high.
    Rows {
        h: usize,
        rows: &'a (dyn Fn(usize, usize) -> Result<Tensor> + Sync),
    },
}

impl Lookup<'_> {
    /// Rows `[r0, r1)` of the lookup.
    pub fn rows(&self, (r0, r1): (usize, usize)) -> Result<Tensor> {
        match self {
            Self::Whole(t) => rows_of(t, (r0, r1)),
            Self::Rows { rows, .. } => rows(r0, r1),
        }
    }

    /// The whole lookup (computed now for [`Lookup::Rows`]).
    pub fn whole(&self) -> Result<std::borrow::Cow<'_, Tensor>> {
        match self {
            Self::Whole(t) => Ok(std::borrow::Cow::Borrowed(t)),
            Self::Rows { h, rows } => Ok(std::borrow::Cow::Owned(rows(0, *h)?)),
        }
    }
}

/// What a streamed GRU band hands the next one ([`ConvGru::forward_stream`]): the tile
/// rows q and zr have done, the products of x of zr's tile rows past q's, zr's rows past
/// q's (their z) and r * h's rows from one row above them (each with its first row).
#[derive(Default)]
pub struct GruStream {
    q_next: usize,
    zr_next: usize,
    lead: Option<LeadProducts>,
    zr_tail: Option<(Tensor, usize)>,
    rh_tail: Option<(Tensor, usize)>,
}

/// The pieces of a map's rows a streamed band reads: the rows the band above handed on
/// (if any), then `own` (each a tensor and its first row).
fn tail_then<'a>(
    tail: &'a Option<(Tensor, usize)>,
    own: (&'a Tensor, usize),
) -> Vec<(&'a Tensor, usize)> {
    tail.iter()
        .map(|(t, r)| (t, *r))
        .chain(std::iter::once(own))
        .collect()
}

/// Rows `rows` of a map held in pieces (each a tensor and its first row, one after the
/// other) as one tensor.
fn gather_pieces(pieces: &[(&Tensor, usize)], (r0, r1): (usize, usize)) -> Result<Tensor> {
    let mut parts: Vec<RowsPart<'_>> = Vec::with_capacity(pieces.len());
    for &(t, p0) in pieces {
        let (a, b) = (p0.max(r0), (p0 + t.dim(2)?).min(r1));
        if a < b {
            parts.push((t, p0, (a, b)));
        }
    }
    gather_rows(&parts)
}

/// Rows `(r0, r1)` of a map held in a tensor from the given row on.
type RowsPart<'a> = (&'a Tensor, usize, (usize, usize));

/// The band of a map that `parts` hold one after another (each part's rows start where the
/// one before ended) as one `[N, C, rows, W]` tensor: one copy, where cropping each part
/// and then concatenating them made two (the same values).
fn gather_rows(parts: &[RowsPart<'_>]) -> Result<Tensor> {
    let (Some(&(first, _, (lo, _))), Some(&(_, _, (_, hi)))) = (parts.first(), parts.last()) else {
        return Err(crate::ModelError::Input("no rows to gather".into()));
    };
    if parts.windows(2).any(|p| p[0].2 .1 != p[1].2 .0) || lo > hi {
        return Err(crate::ModelError::Input(format!(
            "rows to gather that do not follow one another: {:?}",
            parts.iter().map(|p| p.2).collect::<Vec<_>>()
        )));
    }
    let (n, c, _, w) = first.dims4("gather_rows")?;
    let mut out = Tensor::for_overwrite(&[n, c, hi - lo, w]);
    for &(t, row0, rows) in parts {
        bands::copy_rows_at(t, row0, &mut out, lo, rows)?;
    }
    Ok(out)
}

/// Rows `rows` of `band` as a part for [`gather_rows`]; an error where they are not all
/// exact (the plan and the band's computation disagree).
fn exact_rows(band: &Band, rows: (usize, usize)) -> Result<RowsPart<'_>> {
    if rows.0 < band.exact.0 || rows.1 > band.exact.1 {
        return Err(crate::ModelError::Input(format!(
            "rows {}..{} of a band exact on {}..{} only",
            rows.0, rows.1, band.exact.0, band.exact.1
        )));
    }
    Ok((&band.t, band.row0, rows))
}

/// Rows `[r0, r1)` of a map from `band`, its rows from `band_row0` on.
fn crop_rows(band: &Tensor, band_row0: usize, (r0, r1): (usize, usize)) -> Result<Tensor> {
    rows_of(band, (r0 - band_row0, r1 - band_row0))
}

/// Rows `[r0, r1)` of the old hidden state while the rows of `map` above `done` already hold
/// the new one: those come from `saved`, the old rows from its first row up to `done`.
fn old_rows(
    map: &Tensor,
    saved: Option<&(usize, Tensor)>,
    done: usize,
    (r0, r1): (usize, usize),
) -> Result<Tensor> {
    if r0 >= done {
        return rows_of(map, (r0, r1));
    }
    let Some((s0, old)) = saved.filter(|(s0, _)| *s0 <= r0) else {
        return Err(crate::ModelError::Input(format!(
            "old rows {r0}..{done} of the hidden state were not kept"
        )));
    };
    let above = crop_rows(old, *s0, (r0, done.min(r1)))?;
    if r1 <= done {
        return Ok(above);
    }
    Ok(ops::cat(&[&above, &rows_of(map, (done, r1))?], 2)?)
}

/// Context-biased ConvGRUs at two or three levels, finest first (IGEV's, GREAT-RAFT's and
/// RAFT-Stereo's update blocks): the coarsest reads pool2x(net[1]); the middle one
/// pool2x(net[0]) and, with three levels, interp(net[2]); the finest the motion features
/// and interp(net[1]).
struct ContextGrus {
    fine: ConvGru,
    mid: ConvGru,
    coarse: Option<ConvGru>,
}

impl ContextGrus {
    /// `names` finest first; `levels` 2 or 3 (with 2 the coarsest GRU is not loaded: its
    /// checkpoint keys are optional); `motion` channels of the finest GRU's motion input.
    fn load(
        vb: &WeightPath<'_>,
        names: [&str; 3],
        levels: usize,
        c: usize,
        motion: usize,
        tile: WinogradTile,
    ) -> Result<Self> {
        if !(2..=3).contains(&levels) {
            return Err(crate::ModelError::Input(format!(
                "{levels} GRU levels: the update blocks have 2 or 3"
            )));
        }
        let three = levels == 3;
        Ok(Self {
            fine: ConvGru::load(&vb.pp(names[0]), c, motion + c, tile)?,
            mid: ConvGru::load(&vb.pp(names[1]), c, if three { 2 * c } else { c }, tile)?,
            coarse: if three {
                Some(ConvGru::load(&vb.pp(names[2]), c, c, tile)?)
            } else {
                None
            },
        })
    }

    fn levels(&self) -> usize {
        2 + usize::from(self.coarse.is_some())
    }

    fn check(&self, net: &[Tensor], inp: &[Vec<Tensor>]) -> Result<()> {
        let n = self.levels();
        if net.len() != n || inp.len() != n {
            return Err(crate::ModelError::Input(format!(
                "the update block has {n} GRU levels, got {} hidden states and {} contexts",
                net.len(),
                inp.len()
            )));
        }
        Ok(())
    }

    /// The coarsest GRU (three levels; nothing with two).
    fn coarse_step(&self, net: &mut [Tensor], inp: &[Vec<Tensor>]) -> Result<()> {
        self.check(net, inp)?;
        if let Some(gru) = &self.coarse {
            net[2] = gru.forward(&net[2], Some(&inp[2]), &[&pool2x(&net[1])?])?;
        }
        Ok(())
    }

    /// The middle GRU.
    fn mid_step(&self, net: &mut [Tensor], inp: &[Vec<Tensor>]) -> Result<()> {
        self.check(net, inp)?;
        let pooled = pool2x(&net[0])?;
        net[1] = if net.len() == 3 {
            let up = interp(&net[2], &net[1])?;
            self.mid.forward(&net[1], Some(&inp[1]), &[&pooled, &up])?
        } else {
            self.mid.forward(&net[1], Some(&inp[1]), &[&pooled])?
        };
        Ok(())
    }

    /// The coarser GRUs, then `motion()` (its channel blocks) and the finest.
    fn step(
        &self,
        net: &mut [Tensor],
        inp: &[Vec<Tensor>],
        motion: impl FnOnce() -> Result<Vec<Tensor>>,
    ) -> Result<()> {
        self.coarse_step(net, inp)?;
        self.mid_step(net, inp)?;
        let m = motion()?;
        let up = interp(&net[1], &net[0])?;
        let parts: Vec<&Tensor> = m.iter().chain(std::iter::once(&up)).collect();
        net[0] = self.fine.forward(&net[0], Some(&inp[0]), &parts)?;
        Ok(())
    }

    /// [`ContextGrus::step`] and then `head` on the new finest hidden state, with the
    /// finest level computed band by band as `bands` say ([`fine_step_banded`]); returns
    /// the head's output.
    #[allow(clippy::too_many_arguments)]
    fn step_banded(
        &self,
        net: &mut [Tensor],
        inp: &[Vec<Tensor>],
        encoder: &BasicMotionEncoder,
        head: &DispHead,
        flow: &Tensor,
        cv: &Lookup<'_>,
        bands: &[FineBand],
    ) -> Result<Tensor> {
        self.coarse_step(net, inp)?;
        self.mid_step(net, inp)?;
        let [cz, cr, cq] = inp[0].as_slice() else {
            return Err(crate::ModelError::Input(format!(
                "ConvGRU needs 3 context maps (cz, cr, cq), got {}",
                inp[0].len()
            )));
        };
        let full_h = net[0].dim(2)?;
        let mut stream = GruStream::default();
        let streamed = self.fine.stream_tile().is_some();
        let gru = |hid: &Tensor, band: &FineBand, mut inputs: Vec<Tensor>| {
            if streamed {
                let (rows, ctx) = ((band.gru.0, full_h), (cz, cr, cq));
                return self.fine.forward_stream(
                    hid,
                    ctx,
                    rows,
                    &mut inputs,
                    band.new_h.1,
                    &mut stream,
                );
            }
            self.fine.forward_rows(
                hid,
                (ZrBiases::Split(cz, cr), cq),
                (band.gru.0, full_h),
                &mut inputs,
                true,
            )
        };
        fine_step_banded(net, encoder, head, flow, cv, bands, gru)
    }
}

/// The finest level's update band by band as `bands` say ([`fine_bands`]), after the
/// coarser levels' (`net[1]` is the next level's new hidden state): `encoder` on rows of
/// `flow` (the disparity, or RAFT's 2-channel flow) and `cv`, `gru(h, row0, inputs)` (the
/// finest GRU on a band of rows from `row0` of its hidden state and of [motion features,
/// flow, interp(net[1])]), then `head` on the new hidden state; returns the head's output.
/// The same bits as the whole-map step, with a band's maps at a time instead of whole
/// ones: per band only its exact rows are kept, written over the old hidden state once
/// the old rows that the bands below read are saved.
fn fine_step_banded(
    net: &mut [Tensor],
    encoder: &BasicMotionEncoder,
    head: &DispHead,
    flow: &Tensor,
    cv: &Lookup<'_>,
    bands: &[FineBand],
    mut gru: impl FnMut(&Tensor, &FineBand, Vec<Tensor>) -> Result<Band>,
) -> Result<Tensor> {
    let (n, _, h, w) = net[0].dims4("finest GRU level")?;
    // The new hidden state is written over the old one band by band (top down). The
    // old rows that bands further down still read (their GRU halo above their output
    // rows) are saved first: a few rows instead of a second whole map.
    let mut saved: Option<(usize, Tensor)> = None;
    let mut done = 0;
    let mut out: Option<Tensor> = None;
    // Rows the band above computed that this one reads: the new hidden state's below its
    // output (from its first row), and motion features below the GRU input's top.
    let mut new_below: Option<(usize, Tensor)> = None;
    let mut features_below: Option<(usize, Tensor)> = None;
    // Rows `(r0, r1)` of a handed-down band (from its first row) as a part for
    // `gather_rows`, none where empty.
    fn handed(
        below: &Option<(usize, Tensor)>,
        (r0, r1): (usize, usize),
    ) -> Result<Option<RowsPart<'_>>> {
        if r0 >= r1 {
            return Ok(None);
        }
        match below {
            Some((b0, t)) if *b0 <= r0 && r1 <= b0 + t.dim(2)? => Ok(Some((t, *b0, (r0, r1)))),
            _ => Err(crate::ModelError::Input(format!(
                "rows {r0}..{r1} of the finest GRU level were not handed down"
            ))),
        }
    }
    for (i, band) in bands.iter().enumerate() {
        let later = &bands[i + 1..];
        let fresh = if band.new_h.0 < band.new_h.1 {
            // Motion features for the GRU's rows: those the band above made, then this
            // band's.
            let m = if band.features.0 < band.features.1 {
                let (disp, cv) = (rows_of(flow, band.motion)?, cv.rows(band.motion)?);
                Some(encoder.features_band(&disp, &cv, band.motion.0, h)?)
            } else {
                None
            };
            let mut parts: Vec<RowsPart<'_>> =
                handed(&features_below, (band.gru.0, band.features.0))?
                    .into_iter()
                    .collect();
            if let Some(m) = &m {
                parts.push(exact_rows(m, band.features)?);
            }
            let motion = gather_rows(&parts)?;
            drop(parts);
            drop(m);
            // What the next band that runs its GRU reads of these.
            features_below = match later.iter().find(|b| b.gru.0 < b.gru.1) {
                Some(next) if next.gru.0 < band.gru.1 => Some((
                    next.gru.0,
                    crop_rows(&motion, band.gru.0, (next.gru.0, band.gru.1))?,
                )),
                _ => None,
            };
            let up = ops::interpolate_bilinear_ac_rows(&net[1], h, w, band.gru.0, band.gru.1)?;
            let inputs = vec![motion, rows_of(flow, band.gru)?, up];
            let hid = old_rows(&net[0], saved.as_ref(), done, band.gru)?;
            let new = gru(&hid, band, inputs)?;
            drop(hid);
            Some(new)
        } else {
            None
        };
        let keep = later
            .iter()
            .filter(|b| b.gru.0 < b.gru.1)
            .map(|b| b.gru.0)
            .min();
        saved = match keep.filter(|&k| k < band.out.1) {
            Some(k) => Some((k, old_rows(&net[0], saved.as_ref(), done, (k, band.out.1))?)),
            None => None,
        };
        // The head's rows of the new hidden state: above the output from the map (the
        // bands above wrote them), then the band above's, then this band's.
        let mut parts: Vec<RowsPart<'_>> = Vec::with_capacity(3);
        if band.head.0 < band.out.0 {
            parts.push((&net[0], 0, (band.head.0, band.out.0)));
        }
        parts.extend(handed(
            &new_below,
            (band.out.0.max(band.head.0), band.new_h.0.min(band.head.1)),
        )?);
        if let Some(new) = &fresh {
            if band.new_h.0 < band.head.1 {
                parts.push(exact_rows(new, (band.new_h.0, band.head.1))?);
            }
        }
        let x = gather_rows(&parts)?;
        drop(parts);
        bands::copy_rows(&x, band.head.0, &mut net[0], band.out)?;
        done = band.out.1;
        // What the bands below read of the new hidden state past this band's output: of
        // the rows handed down, then of this band's (a stream's run to the tile's end).
        let mut below: Vec<RowsPart<'_>> = handed(&new_below, (band.out.1, band.new_h.0))?
            .into_iter()
            .collect();
        if let Some(new) = &fresh {
            let from = band.out.1.max(band.new_h.0);
            if from < band.new_h.1 {
                below.push(exact_rows(new, (from, band.new_h.1))?);
            }
        }
        let next_below = match below.is_empty() {
            true => None,
            false => Some((band.out.1, gather_rows(&below)?)),
        };
        drop(below);
        drop(fresh);
        new_below = next_below;
        let y = head.forward_band(&x, band.head.0, h)?;
        drop(x);
        let (y, y0) = exact_rows(&y, band.out).map(|(t, r0, _)| (t, r0))?;
        let dst = out.get_or_insert_with(|| Tensor::for_overwrite(&[n, y.shape()[1], h, w]));
        bands::copy_rows(y, y0, dst, band.out)?;
    }
    if done != h {
        return Err(crate::ModelError::Input(format!(
            "the finest GRU level's bands end at row {done} of {h}"
        )));
    }
    out.ok_or_else(|| crate::ModelError::Input("no band of the finest GRU level".into()))
}

/// `BasicMultiUpdateBlock` with n_gru_layers = 3, IGEV variant (mask_feat_4 returned as is).
pub struct BasicMultiUpdateBlock {
    encoder: BasicMotionEncoder,
    grus: ContextGrus,
    disp_head: DispHead,
    mask_feat_4: Conv2d,
}

impl BasicMultiUpdateBlock {
    pub fn load(vb: &WeightPath<'_>, c: usize, cv_channels: usize) -> Result<Self> {
        let tile = UpdateTiles::IGEV;
        Ok(Self {
            encoder: BasicMotionEncoder::load(&vb.pp("encoder"), cv_channels, tile)?,
            grus: ContextGrus::load(vb, GREAT_GRUS, 3, c, 128, tile)?,
            disp_head: DispHead::load(&vb.pp("disp_head"), c, 256, 1, tile)?,
            mask_feat_4: Conv2d::square(&vb.pp("mask_feat_4").pp(0), c, 32, 3, 1, 1, true)?,
        })
    }

    /// The mask features for context upsampling. In test mode only the last iteration's
    /// are used, so they are computed once from the final hidden state instead of every
    /// iteration (same values: they depend on net[0] alone).
    pub fn mask_features(&self, net04: &Tensor) -> Result<Tensor> {
        self.mask_feat_4.forward_act(net04, Act::Relu)
    }

    /// The bands of the finest level's update (motion encoder, gru04, disparity head) at
    /// a 1/4-resolution map `h` rows high under `banding`; empty where it runs whole.
    pub fn fine_bands(&self, h: usize, banding: Banding) -> Vec<FineBand> {
        let gru = |r: &BandRows| self.grus.fine.band(r);
        let stream = self.grus.fine.stream_tile();
        fine_bands(&self.encoder, gru, &self.disp_head, h, banding, stream)
    }

    /// One iteration: gru16, gru08, motion encoder + gru04, disparity head; returns the
    /// disparity update. `net` is updated in place. Under a plan with
    /// [`crate::MemoryPlan::gru_bands`] the finest level runs in row bands
    /// ([`BasicMultiUpdateBlock::fine_bands`]; the same bits), except when tracing (the
    /// motion features are traced whole).
    pub fn forward(
        &self,
        net: &mut [Tensor; 3],
        inp: &[Vec<Tensor>],
        cv: &Lookup<'_>,
        disp: &Tensor,
        trace: &mut Trace,
        name: &str,
    ) -> Result<Tensor> {
        if !trace.enabled() {
            let bands = self.fine_bands(net[0].dim(2)?, trace.plan().gru_bands);
            if !bands.is_empty() {
                return self.grus.step_banded(
                    net,
                    inp,
                    &self.encoder,
                    &self.disp_head,
                    disp,
                    cv,
                    &bands,
                );
            }
        }
        self.grus.step(net, inp, || {
            // motion features = cat(features, disp), fed to gru04 as two channel blocks.
            let motion = self.encoder.features(disp, &*cv.whole()?)?;
            trace.put_with(format!("{name}.motion_features"), || {
                ops::cat(&[&motion, disp], 1).ok()
            });
            Ok(vec![motion, disp.clone()])
        })?;
        self.disp_head.forward(&net[0])
    }
}

/// `BasicRAFTMultiUpdateBlock` (GREAT-RAFT), which is RAFT-Stereo's `BasicMultiUpdateBlock`:
/// RAFT's motion encoder on the 2-channel flow, context-biased GRUs at 2 or 3 levels, a flow
/// head, and the convex-upsampling mask head (scaled by 0.25).
pub struct BasicRaftMultiUpdateBlock {
    encoder: BasicMotionEncoder,
    grus: ContextGrus,
    /// The flow head with conv2's x output alone: its y output is zeroed by the caller
    /// (delta_flow[:, 1] = 0), so it is computed only on request ([`Self::delta_y`]).
    flow_head: DispHead,
    flow_head_y: Conv2d,
    mask0: Conv2d,
    mask2: Conv2d,
}

impl BasicRaftMultiUpdateBlock {
    /// GREAT-RAFT's: GRUs gru04/08/16, three levels. `factor`: the upsampling factor
    /// 2^n_downsample (the mask has 9 * factor^2 channels).
    pub fn load(vb: &WeightPath<'_>, c: usize, cv_channels: usize, factor: usize) -> Result<Self> {
        Self::load_named(vb, c, cv_channels, factor, GREAT_GRUS, 3)
    }

    /// With the GRUs named `gru_names` (finest first; [`GREAT_GRUS`] or [`RAFT_STEREO_GRUS`])
    /// at `levels` (n_gru_layers: 2 or 3) levels.
    pub fn load_named(
        vb: &WeightPath<'_>,
        c: usize,
        cv_channels: usize,
        factor: usize,
        gru_names: [&str; 3],
        levels: usize,
    ) -> Result<Self> {
        let mask = vb.pp("mask");
        let tile = UpdateTiles::RAFT;
        let (flow_head, flow_head_y) =
            DispHead::load(&vb.pp("flow_head"), c, 256, 2, tile)?.split_first_output()?;
        Ok(Self {
            encoder: BasicMotionEncoder::load_raft(&vb.pp("encoder"), cv_channels)?,
            grus: ContextGrus::load(vb, gru_names, levels, c, 128, UpdateTiles::RAFT_GRUS)?,
            flow_head,
            flow_head_y,
            mask0: Conv2d::square(&mask.pp(0), c, 256, 3, 1, 1, true)?,
            mask2: Conv2d::square(&mask.pp(2), 256, 9 * factor * factor, 1, 1, 0, true)?,
        })
    }

    /// RAFT-Stereo's `slow_fast_gru` step before each iteration's update, the official
    /// `update_block(..., iter08=False, update=False)` calls: with three levels the coarsest
    /// GRU alone, then the coarsest and the middle one; with two levels the middle one.
    /// `net` is updated in place.
    pub fn slow_fast(&self, net: &mut [Tensor], inp: &[Vec<Tensor>]) -> Result<()> {
        if self.grus.levels() == 3 {
            self.grus.coarse_step(net, inp)?;
            self.grus.coarse_step(net, inp)?;
        }
        self.grus.mid_step(net, inp)
    }

    /// `0.25 * mask(net04)`: the convex-upsampling weights (before their softmax). Only the
    /// last iteration's are used in test mode, so they are computed once, after it.
    pub fn mask(&self, net04: &Tensor) -> Result<Tensor> {
        let m = self
            .mask2
            .forward(&self.mask0.forward_act(net04, Act::Relu)?)?;
        Ok(ops::mul_scalar(&m, 0.25))
    }

    /// [`Self::mask`] in row bands of at most `rows` rows under `Banding::Rows(rows)` (the
    /// plan's [`crate::MemoryPlan::gru_bands`]), whole otherwise: the same bits, with a
    /// band of mask0's 256-channel map at a time instead of the whole one (at 1/4
    /// resolution, larger than the GRU loop's banded maps).
    pub fn mask_banded(&self, net04: &Tensor, banding: Banding) -> Result<Tensor> {
        let (n, _, h, w) = net04.dims4("mask")?;
        let Banding::Rows(rows) = banding else {
            return self.mask(net04);
        };
        let outs = band_outputs(h, rows);
        let stack = |r: &BandRows| {
            r.conv(RowConv::of(&self.mask0))?
                .conv(RowConv::of(&self.mask2))
        };
        let plan: Option<Vec<_>> = outs
            .iter()
            .map(|&out| Some((out, bands::input_rows_for(stack, out, h, TILE_GRID)?)))
            .collect();
        let Some(plan) = plan.filter(|p| p.len() > 1) else {
            return self.mask(net04);
        };
        let mut mask = Tensor::for_overwrite(&[n, self.mask2.out_channels(), h, w]);
        for (out, rows) in plan {
            let hidden = self.mask0.forward_act(&rows_of(net04, rows)?, Act::Relu)?;
            let mut m = self.mask2.forward(&hidden)?;
            drop(hidden);
            // The same product as mul_scalar's, in place.
            m.map_inplace(|v| v * 0.25);
            bands::copy_rows(&m, rows.0, &mut mask, out)?;
        }
        Ok(mask)
    }

    /// The bands of the finest level's update (motion encoder, finest GRU, flow head) at a
    /// finest level `h` rows high under `banding`; empty where it runs whole.
    pub fn fine_bands(&self, h: usize, banding: Banding) -> Vec<FineBand> {
        let gru = |r: &BandRows| self.grus.fine.band(r);
        let stream = self.grus.fine.stream_tile();
        fine_bands(&self.encoder, gru, &self.flow_head, h, banding, stream)
    }

    /// The flow head's y output for the hidden state `net04` (the second channel of the
    /// official delta_flow, before it is zeroed): for traces and tests.
    pub fn delta_y(&self, net04: &Tensor) -> Result<Tensor> {
        self.flow_head_y.forward(&self.flow_head.hidden(net04)?)
    }

    /// One iteration on the flow `[N, 2, H, W]` (y channel 0); returns delta_flow's x
    /// channel `[N, 1, H, W]`, the only one used (see [`Self::delta_y`] for the other).
    /// `net` (finest first, one per GRU level) is updated in place. The finest level runs
    /// in row bands under a plan with [`crate::MemoryPlan::gru_bands`], as
    /// [`BasicMultiUpdateBlock::forward`]'s.
    pub fn forward(
        &self,
        net: &mut [Tensor],
        inp: &[Vec<Tensor>],
        cv: &Lookup<'_>,
        flow: &Tensor,
        trace: &mut Trace,
        name: &str,
    ) -> Result<Tensor> {
        if !trace.enabled() {
            let h = net.first().map_or(Ok(0), |n| n.dim(2))?;
            let bands = self.fine_bands(h, trace.plan().gru_bands);
            if !bands.is_empty() {
                return self.grus.step_banded(
                    net,
                    inp,
                    &self.encoder,
                    &self.flow_head,
                    flow,
                    cv,
                    &bands,
                );
            }
        }
        self.grus.step(net, inp, || {
            let motion = self.encoder.features(flow, &*cv.whole()?)?;
            trace.put_with(format!("{name}.motion_features"), || {
                ops::cat(&[&motion, flow], 1).ok()
            });
            Ok(vec![motion, flow.clone()])
        })?;
        self.flow_head.forward(&net[0])
    }
}

/// `BasicSelectiveMultiUpdateBlock` with n_gru_layers = 3 (non-RAFT form): Selective GRUs
/// blended by the context's spatial attention, no context biases in the official code (the
/// context map is an input of every GRU instead: its share is computed once here, see
/// [`BasicSelectiveMultiUpdateBlock::contexts`]), and mask_feat_4 scaled by 0.25.
pub struct BasicSelectiveMultiUpdateBlock {
    encoder: BasicMotionEncoder,
    gru04: SelectiveGru,
    gru08: SelectiveGru,
    gru16: SelectiveGru,
    disp_head: DispHead,
    mask_feat_4: Conv2d,
}

impl BasicSelectiveMultiUpdateBlock {
    pub fn load(vb: &WeightPath<'_>, c: usize, cv_channels: usize) -> Result<Self> {
        let tile = UpdateTiles::IGEV;
        Ok(Self {
            encoder: BasicMotionEncoder::load(&vb.pp("encoder"), cv_channels, tile)?,
            gru04: SelectiveGru::load(&vb.pp("gru04"), c, 128 + 2 * c, c, tile)?,
            gru08: SelectiveGru::load(&vb.pp("gru08"), c, 3 * c, c, tile)?,
            gru16: SelectiveGru::load(&vb.pp("gru16"), c, 2 * c, c, tile)?,
            disp_head: DispHead::load(&vb.pp("disp_head"), c, 256, 1, tile)?,
            mask_feat_4: Conv2d::square(&vb.pp("mask_feat_4").pp(0), c, 32, 3, 1, 1, true)?,
        })
    }

    /// `0.25 * relu(mask_feat_4(net04))`, computed once after the last iteration (see
    /// [`BasicMultiUpdateBlock::mask_features`]).
    pub fn mask_features(&self, net04: &Tensor) -> Result<Tensor> {
        let m = self.mask_feat_4.forward_act(net04, Act::Relu)?;
        Ok(ops::mul_scalar(&m, 0.25))
    }

    /// The context biases of the three levels' GRUs from the channel-attended context
    /// maps `inp` (1/4, 1/8, 1/16): computed once, used by every iteration.
    /// With `small_per_use` (the lean plan, where the finest level runs in bands) the
    /// 1x1 branches' biases are computed at each iteration from the context maps, which
    /// are kept instead ([`SelectiveGru::context`]): two thirds less held for them, 504 MB
    /// at Middlebury-F.
    pub fn contexts(&self, inp: [Tensor; 3], small_per_use: bool) -> Result<Vec<SelectiveContext>> {
        let [i04, i08, i16] = inp;
        Ok(vec![
            self.gru04.context(i04, small_per_use)?,
            self.gru08.context(i08, small_per_use)?,
            self.gru16.context(i16, small_per_use)?,
        ])
    }

    /// The bands of the finest level's update (motion encoder, gru04's two branches and
    /// their blend, disparity head) at a 1/4-resolution map `h` rows high under `banding`;
    /// empty where it runs whole.
    pub fn fine_bands(&self, h: usize, banding: Banding) -> Vec<FineBand> {
        let gru = |r: &BandRows| self.gru04.band(r);
        let stream = self.gru04.large_gru.stream_tile();
        fine_bands(&self.encoder, gru, &self.disp_head, h, banding, stream)
    }

    /// One iteration; returns the disparity update. `ctx` are the levels' context biases
    /// ([`BasicSelectiveMultiUpdateBlock::contexts`]), `attn` the context's spatial
    /// attention `[N, 1, h, w]` per level. The finest level runs in row bands under a plan
    /// with [`crate::MemoryPlan::gru_bands`], as [`BasicMultiUpdateBlock::forward`]'s.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        net: &mut [Tensor; 3],
        ctx: &[SelectiveContext],
        attn: &[Tensor],
        cv: &Lookup<'_>,
        disp: &Tensor,
        trace: &mut Trace,
        name: &str,
    ) -> Result<Tensor> {
        let bands = if trace.enabled() {
            Vec::new()
        } else {
            self.fine_bands(net[0].dim(2)?, trace.plan().gru_bands)
        };
        net[2] = self.gru16.forward_traced(
            &attn[2],
            &net[2],
            &ctx[2],
            &[&pool2x(&net[1])?],
            trace,
            &format!("{name}.update_block.gru16"),
        )?;
        net[1] = self.gru08.forward_traced(
            &attn[1],
            &net[1],
            &ctx[1],
            &[&pool2x(&net[0])?, &interp(&net[2], &net[1])?],
            trace,
            &format!("{name}.update_block.gru08"),
        )?;
        if !bands.is_empty() {
            let mut stream = GruStream::default();
            let streamed = self.gru04.large_gru.stream_tile().is_some();
            let gru = |hid: &Tensor, band: &FineBand, inputs: Vec<Tensor>| {
                let g = &self.gru04;
                match streamed {
                    true => g.forward_stream(&attn[0], hid, &ctx[0], band, inputs, &mut stream),
                    false => g.forward_rows(&attn[0], hid, &ctx[0], band.gru.0, inputs),
                }
            };
            return fine_step_banded(net, &self.encoder, &self.disp_head, disp, cv, &bands, gru);
        }
        let motion = self.encoder.features(disp, &*cv.whole()?)?;
        trace.put_with(format!("{name}.motion_features"), || {
            ops::cat(&[&motion, disp], 1).ok()
        });
        // gru04 reads cat(inp04, motion features, interp(net08)), motion = cat(., disp);
        // inp04 enters through ctx.
        net[0] = self.gru04.forward_traced(
            &attn[0],
            &net[0],
            &ctx[0],
            &[&motion, disp, &interp(&net[1], &net[0])?],
            trace,
            &format!("{name}.update_block.gru04"),
        )?;
        self.disp_head.forward(&net[0])
    }
}
