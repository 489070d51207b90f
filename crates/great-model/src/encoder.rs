//! The RAFT-Stereo encoders: `ResidualBlock` (BatchNorm or InstanceNorm), `BasicEncoder`
//! (the feature network `fnet` of GREAT-RAFT and RAFT-Stereo, InstanceNorm) and
//! `MultiBasicEncoder` (the context network `cnet` of every network: BatchNorm, or
//! InstanceNorm in RAFT-Stereo's RVC model; RAFT-Stereo names its heads after 1/8).

use crate::bands::{BandRows, Banding, RowConv};
use crate::layers::{Act, Conv2d, Norm, IN_EPS};
use crate::{ModelError, Result};
use great_kernels::WinogradTile;
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;

mod stream;

/// A conv followed by the residual block's norm: BatchNorm at `norm` folded into the conv,
/// or InstanceNorm applied after it (no parameters, so no keys).
struct NormedConv {
    conv: Conv2d,
    instance: bool,
}

impl NormedConv {
    fn load(conv: Conv2d, norm: Norm, bn: &WeightPath<'_>) -> Result<Self> {
        Ok(match norm {
            Norm::Batch => Self {
                conv: conv.fold_bn(bn)?,
                instance: false,
            },
            Norm::Instance => Self {
                conv,
                instance: true,
            },
            Norm::None => Self {
                conv,
                instance: false,
            },
        })
    }

    fn fast_winograd(self) -> Result<Self> {
        Ok(Self {
            conv: self.conv.fast_winograd(WinogradTile::F4)?,
            ..self
        })
    }

    /// The band this conv makes of `r`; `None` for InstanceNorm (its statistics are the
    /// whole map's, so no band of it is exact).
    fn band(&self, r: &BandRows) -> Option<BandRows> {
        if self.instance {
            return None;
        }
        r.conv(RowConv::of(&self.conv))
    }

    fn forward(&self, x: &Tensor, act: Act) -> Result<Tensor> {
        if !self.instance {
            return self.conv.forward_act(x, act);
        }
        let mut y = self.conv.forward(x)?;
        crate::layers::instance_norm_act_(&mut y, act)?;
        Ok(y)
    }
}

/// `ResidualBlock(cin, c, norm_fn, stride)`:
/// relu(x' + relu(norm2(conv2(relu(norm1(conv1 x)))))), x' = norm3(conv1x1(x)) when the block
/// changes stride or width. BatchNorm is folded into the convs; InstanceNorm (no affine,
/// eps 1e-5) runs after them.
pub struct ResidualBlock {
    conv1: NormedConv,
    conv2: NormedConv,
    downsample: Option<NormedConv>,
    /// conv2 in groups of output channels (InstanceNorm blocks with an identity skip):
    /// for [`ResidualBlock::forward_in_place`].
    conv2_groups: Vec<(usize, Conv2d)>,
}

/// Output channels per group of [`ResidualBlock::forward_in_place`]: 64-channel blocks
/// in 4 groups (a quarter map of transient each).
const IN_PLACE_GROUP: usize = 16;

impl ResidualBlock {
    /// `norm` is [`Norm::Batch`] (keys `norm1`, `norm2`, `downsample.1`) or
    /// [`Norm::Instance`] (no norm keys).
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        c: usize,
        stride: usize,
        norm: Norm,
    ) -> Result<Self> {
        let conv1 = NormedConv::load(
            Conv2d::square(&vb.pp("conv1"), cin, c, 3, stride, 1, true)?,
            norm,
            &vb.pp("norm1"),
        )?;
        let conv2 = NormedConv::load(
            Conv2d::square(&vb.pp("conv2"), c, c, 3, 1, 1, true)?,
            norm,
            &vb.pp("norm2"),
        )?;
        let downsample = if stride == 1 && cin == c {
            None
        } else {
            // `norm3` and `downsample.1` are one module registered twice; the key policy
            // (crate::keys) resolves the alias, we read `downsample.1`.
            let ds = vb.pp("downsample");
            Some(NormedConv::load(
                Conv2d::square(&ds.pp(0), cin, c, 1, stride, 0, true)?,
                norm,
                &ds.pp(1),
            )?)
        };
        let conv2_groups = if conv2.instance && downsample.is_none() && c > IN_PLACE_GROUP {
            (0..c)
                .step_by(IN_PLACE_GROUP)
                .map(|at| {
                    let len = IN_PLACE_GROUP.min(c - at);
                    Ok((at, conv2.conv.output_channels(at, len)?))
                })
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
            conv2_groups,
        })
    }

    /// The block's 3x3 convolutions on Winograd F(4x4) where they run Winograd (stride 1):
    /// for the encoders' layer1 and layer2, the most expensive convolutions outside the
    /// update block (64 channels at every pixel, 96 at every second), whose F(4x4) error
    /// measured within the rule with margin on every golden (docs/numerics.md).
    pub fn fast_winograd(self) -> Result<Self> {
        Ok(Self {
            conv1: self.conv1.fast_winograd()?,
            conv2: self.conv2.fast_winograd()?,
            downsample: self.downsample,
            conv2_groups: self
                .conv2_groups
                .into_iter()
                .map(|(at, c)| Ok((at, c.fast_winograd(WinogradTile::F4)?)))
                .collect::<Result<_>>()?,
        })
    }

    /// [`ResidualBlock::forward`], consuming its input: with an InstanceNorm conv2 and an
    /// identity skip, conv2 runs a group of output channels at a time (each channel is the
    /// same dot products as in the whole layer, and InstanceNorm is per channel), and
    /// `relu(x + y)` of the group is written over the group's channels of x, which nothing
    /// reads any more. Other blocks run [`ResidualBlock::forward`] and free x after it.
    pub fn forward_in_place(&self, x: Tensor) -> Result<Tensor> {
        if self.conv2_groups.is_empty() {
            return self.forward(&x);
        }
        let y1 = self.conv1.forward(&x, Act::Relu)?;
        let mut x = x;
        let (n, c, h, w) = x.dims4("ResidualBlock")?;
        let plane = h * w;
        for (at, conv) in &self.conv2_groups {
            let mut y = conv.forward(&y1)?;
            crate::layers::instance_norm_act_(&mut y, Act::Relu)?;
            let len = y.dim(1)?;
            let dst = x.data_mut();
            for (b, src) in y.data().chunks_exact(len * plane).enumerate() {
                let to = (b * c + at) * plane;
                // relu(y + x) as in forward (x + y == y + x), on all threads (at
                // Middlebury-F a group is 16 planes of 6 M pixels).
                use rayon::prelude::*;
                dst[to..to + len * plane]
                    .par_chunks_mut(1 << 16)
                    .zip(src.par_chunks(1 << 16))
                    .for_each(|(d, s)| {
                        d.iter_mut()
                            .zip(s)
                            .for_each(|(d, &v)| *d = great_tensor::ops::relu_f(v + *d))
                    });
            }
            debug_assert!(n * len * plane == y.len());
        }
        Ok(x)
    }

    /// The band [`ResidualBlock::forward`] makes of an input band `r`.
    pub fn band(&self, r: &BandRows) -> Option<BandRows> {
        let y = self.conv2.band(&self.conv1.band(r)?)?;
        let skip = match &self.downsample {
            Some(d) => d.band(r)?,
            None => *r,
        };
        y.meet(&skip)
    }

    /// # Shapes
    /// `[N, Cin, H, W] -> [N, C, H/stride, W/stride]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // At full resolution each map is 64 x H x W: the first conv's output is dropped
        // as soon as the second has run, and the skip is added into the second's output
        // (x + y == y + x) instead of into a copy of x.
        let y1 = self.conv1.forward(x, Act::Relu)?;
        let mut y = if self.conv2.instance {
            self.conv2.conv.forward(&y1)?
        } else {
            self.conv2.forward(&y1, Act::Relu)?
        };
        drop(y1);
        let ds = self
            .downsample
            .as_ref()
            .map(|d| d.forward(x, Act::None))
            .transpose()?;
        let skip = ds.as_ref().unwrap_or(x);
        if self.conv2.instance {
            // relu(relu(norm2(y)) + skip) in the norm's pass: the same bits as the three
            // steps, two passes over the map fewer.
            ops::instance_norm_zip_(&mut y, IN_EPS, skip, |v, s| ops::relu_f(ops::relu_f(v) + s))?;
        } else {
            ops::add_relu_(&mut y, skip)?;
        }
        Ok(y)
    }
}

fn layer(
    vb: &WeightPath<'_>,
    cin: usize,
    c: usize,
    stride: usize,
    norm: Norm,
) -> Result<[ResidualBlock; 2]> {
    Ok([
        ResidualBlock::load(&vb.pp(0), cin, c, stride, norm)?,
        ResidualBlock::load(&vb.pp(1), c, c, 1, norm)?,
    ])
}

/// A [`layer`] on F(4x4): for layer1 and layer2 of both encoders (64 channels at full
/// resolution, 96 at half), where most of the encoders' work is; layer3 and below
/// (128 channels) keep F(2x2) (docs/numerics.md).
fn fast([a, b]: [ResidualBlock; 2]) -> Result<[ResidualBlock; 2]> {
    Ok([a.fast_winograd()?, b.fast_winograd()?])
}

fn run(blocks: &[ResidualBlock], x: &Tensor) -> Result<Tensor> {
    let mut h = blocks[0].forward(x)?;
    for b in &blocks[1..] {
        h = b.forward(&h)?;
    }
    Ok(h)
}

/// The strides of the encoders' 7x7 conv, layer2 and layer3 for `n_downsample` (1, 2 or 3
/// halvings before the first output): `1 + (n > 2)`, `1 + (n > 1)`, `1 + (n > 0)`.
fn trunk_strides(n_downsample: usize) -> Result<[usize; 3]> {
    if !(1..=3).contains(&n_downsample) {
        return Err(ModelError::Input(format!(
            "n_downsample {n_downsample}: the encoders support 1, 2 or 3"
        )));
    }
    let s = |t: usize| 1 + usize::from(n_downsample > t);
    Ok([s(2), s(1), s(0)])
}

/// The most bytes one full-resolution 64-channel map of a trunk band may take: 256 MiB
/// (Middlebury-F's 2976 columns: bands of 352 image rows, 56 output rows).
const BAND_MAP_BYTES: usize = 256 << 20;

/// What both encoders start with: the 7x7 conv (`conv1` + `norm1`, ReLU) and layer1..layer3
/// (64, 96, 128 channels), `n_downsample` halvings in all.
struct EncoderTrunk {
    conv1: NormedConv,
    layers: [[ResidualBlock; 2]; 3],
}

impl EncoderTrunk {
    fn load(vb: &WeightPath<'_>, norm: Norm, n_downsample: usize) -> Result<Self> {
        let [s1, s2, s3] = trunk_strides(n_downsample)?;
        Ok(Self {
            conv1: NormedConv::load(
                Conv2d::square(&vb.pp("conv1"), 3, 64, 7, s1, 3, true)?,
                norm,
                &vb.pp("norm1"),
            )?,
            layers: [
                fast(layer(&vb.pp("layer1"), 64, 64, 1, norm)?)?,
                fast(layer(&vb.pp("layer2"), 64, 96, s2, norm)?)?,
                layer(&vb.pp("layer3"), 96, 128, s3, norm)?,
            ],
        })
    }

    /// # Shapes
    /// `[N, 3, H, W] -> [N, 128, H/2^n, W/2^n]` (n = n_downsample)
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // Block by block, each block's input freed once the next one has it: nested
        // per-layer loops held the layer's input beside the block's three maps (4 maps of
        // 64 x H x W at full resolution instead of 3; the same arithmetic).
        let mut h = self.conv1.forward(x, Act::Relu)?;
        for block in self.layers.iter().flatten() {
            h = block.forward(&h)?;
        }
        Ok(h)
    }

    /// [`EncoderTrunk::forward`] in less memory, the same bits, for an InstanceNorm trunk
    /// (RAFT-Stereo's and GREAT-RAFT's full-resolution feature network, the RVC context
    /// network). With `banding` in rows, one image at a time, the stem's resolution (the
    /// 7x7 conv and layer1) streams in row bands, its maps held as one ([`stream`]);
    /// otherwise, and for the blocks after it, an InstanceNorm residual block with an
    /// identity skip computes its second conv a few output channels at a time into its
    /// input's storage ([`ResidualBlock::forward_in_place`]): two full maps and a quarter
    /// instead of three.
    fn forward_lean(&self, x: &Tensor, banding: Banding) -> Result<Tensor> {
        if let (Banding::Rows(rows), true) = (banding, self.streams()) {
            let n = x.dim(0)?;
            let out = (0..n)
                .map(|i| self.forward_streamed(&ops::narrow(x, 0, i, 1)?, rows))
                .collect::<Result<Vec<_>>>()?;
            if n == 1 {
                return Ok(out.into_iter().next().expect("one image"));
            }
            return Ok(ops::cat(&out.iter().collect::<Vec<_>>(), 0)?);
        }
        let mut h = self.conv1.forward(x, Act::Relu)?;
        for block in self.layers.iter().flatten() {
            h = block.forward_in_place(h)?;
        }
        Ok(h)
    }

    /// The band [`EncoderTrunk::forward`] makes of an input band.
    fn band(&self, r: &BandRows) -> Option<BandRows> {
        let mut b = self.conv1.band(r)?;
        for block in self.layers.iter().flatten() {
            b = block.band(&b)?;
        }
        Some(b)
    }

    /// Output rows per band for at most `rows` and an input `w` columns wide: a multiple
    /// of 4, and few enough that a band's input-resolution map (64 channels) stays within
    /// [`BAND_MAP_BYTES`] (a band holds three), halo included.
    fn band_rows(&self, rows: usize, w: usize) -> usize {
        let down = self.downsampling();
        let per_input_row = 64 * 4 * w.max(1);
        let input_rows = BAND_MAP_BYTES / per_input_row;
        // Room for 64 halo rows each side at the input resolution: what a band read when
        // every band recomputed the whole stack's halo; now that each stage hands its rows
        // down, a band reads about 8 (bench_trunk: 1.03 image rows per row at
        // Middlebury-F), so the bands hold less than the cap.
        let by_bytes = input_rows.saturating_sub(128) / down;
        rows.min(by_bytes).max(4).next_multiple_of(4)
    }

    /// The product of the trunk's strides.
    fn downsampling(&self) -> usize {
        let conv1 = RowConv::of(&self.conv1.conv).s;
        let layers: usize = self
            .layers
            .iter()
            .map(|l| RowConv::of(&l[0].conv1.conv).s)
            .product();
        conv1 * layers
    }

    /// The trunk's stages in order: the 7x7 conv, then every residual block.
    fn stages(&self) -> Vec<TrunkStage<'_>> {
        std::iter::once(TrunkStage::Stem(&self.conv1))
            .chain(self.layers.iter().flatten().map(TrunkStage::Block))
            .collect()
    }

    /// The schedule of [`EncoderTrunk::forward_banded`] for an input `h` rows high and `w`
    /// wide: per band, what each stage computes; `None` where it runs whole.
    fn band_schedule(
        &self,
        h: usize,
        w: usize,
        banding: Banding,
    ) -> Option<Vec<Vec<Option<StageStep>>>> {
        let Banding::Rows(rows) = banding else {
            return None;
        };
        let rows = self.band_rows(rows, w);
        let stages = self.stages();
        // Rows of each stage's input map (the image's, then each stage's output).
        let mut heights = vec![h];
        for stage in &stages {
            let last = *heights.last()?;
            heights.push(stage.band(&BandRows::input(0, last, last))?.full_h);
        }
        let ho = *heights.last()?;
        if rows >= ho {
            return None;
        }
        // Rows each stage has computed so far (they follow one another down its map).
        let mut end = vec![0; stages.len()];
        let mut schedule = Vec::new();
        for a in (0..ho).step_by(rows) {
            let mut need = (a + rows).min(ho);
            let mut steps = vec![None; stages.len()];
            for (i, stage) in stages.iter().enumerate().rev() {
                if need <= end[i] {
                    break;
                }
                let grid = 4 * stage.stride();
                let (r0, r1) = crate::bands::input_rows_for(
                    |r| stage.band(r),
                    (end[i], need),
                    heights[i],
                    grid,
                )?;
                let row0 = stage.band(&BandRows::input(r0, r1 - r0, heights[i]))?.row0;
                steps[i] = Some(StageStep {
                    input: (r0, r1),
                    out_row0: row0,
                    keep: (end[i], need),
                });
                end[i] = need;
                need = r1;
            }
            schedule.push(steps);
        }
        // A stage reads its input from the rows its last step left held: the steps'
        // inputs must move down the map.
        for i in 0..stages.len() {
            let starts: Vec<usize> = schedule
                .iter()
                .filter_map(|s| s[i].map(|t| t.input.0))
                .collect();
            if starts.windows(2).any(|p| p[1] < p[0]) {
                return None;
            }
        }
        Some(schedule)
    }

    /// The image rows `[r0, r1)` each band of [`EncoderTrunk::forward_banded`] reads for
    /// an input `h` rows high; empty where it runs whole.
    fn band_inputs(&self, h: usize, w: usize, banding: Banding) -> Vec<(usize, usize)> {
        self.band_schedule(h, w, banding)
            .map(|s| {
                s.iter()
                    .filter_map(|steps| steps[0].map(|t| t.input))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// [`EncoderTrunk::forward`] computed `rows` output rows at a time, top down: each
    /// stage (the 7x7 conv, each residual block) computes the rows of its map that the
    /// band needs and the bands above did not, from its input's rows with the halo its
    /// own layers need, and keeps the rows the next band will read again; so each stage
    /// computes about each row once, and its halo is its own, not the sum of the stages
    /// above it. The same bits (see [`crate::bands`]), with the full-resolution maps held
    /// one band at a time. Whole maps when `banding` is [`Banding::Whole`], the trunk has
    /// InstanceNorm, or one band would be the whole map anyway.
    fn forward_banded(&self, x: &Tensor, banding: Banding, instance: Banding) -> Result<Tensor> {
        let (n, _, h, w) = x.dims4("encoder trunk")?;
        if banding == Banding::Whole {
            return self.forward(x);
        }
        if self.band(&BandRows::input(0, h, h)).is_none() {
            // InstanceNorm: no band of the whole trunk is exact; its own lean schedule.
            return self.forward_lean(x, instance);
        }
        let Some(schedule) = self.band_schedule(h, w, banding) else {
            return self.forward(x);
        };
        let _reuse = great_tensor::BandReuse::start(crate::bands::BAND_REUSE_BYTES);
        let stages = self.stages();
        let last = stages.len() - 1;
        let ho = schedule
            .iter()
            .filter_map(|s| s[last].map(|t| t.keep.1))
            .max()
            .unwrap_or(0);
        // Per stage, the rows of its output held (from row `.0`) for the next stage.
        let mut held: Vec<Option<(usize, Tensor)>> = vec![None; stages.len()];
        let mut out: Option<Tensor> = None;
        for (k, steps) in schedule.iter().enumerate() {
            for (i, stage) in stages.iter().enumerate() {
                let Some(step) = steps[i] else { continue };
                let (r0, r1) = step.input;
                let input = match i {
                    0 => ops::narrow(x, 2, r0, r1 - r0)?,
                    _ => {
                        let (at, t) = held[i - 1].as_ref().ok_or_else(|| {
                            ModelError::Input(format!("trunk stage {i}: no input rows held"))
                        })?;
                        crate::bands::rows_of_band(t, *at, (r0, r1))?
                    }
                };
                // The rows of the input the next step of this stage reads from on.
                let next = schedule[k + 1..]
                    .iter()
                    .find_map(|s| s[i].map(|t| t.input.0));
                if i > 0 {
                    held[i - 1] = match (next, held[i - 1].take()) {
                        (Some(from), Some((at, t))) if from < at + t.dim(2)? => Some((
                            from,
                            crate::bands::rows_of_band(&t, at, (from, at + t.dim(2)?))?,
                        )),
                        _ => None,
                    };
                }
                let y = stage.forward(&input)?;
                drop(input);
                let new = crate::bands::rows_of_band(&y, step.out_row0, step.keep)?;
                drop(y);
                if i == last {
                    let (_, c, _, wo) = new.dims4("encoder trunk band")?;
                    let dst = out.get_or_insert_with(|| Tensor::for_overwrite(&[n, c, ho, wo]));
                    crate::bands::copy_rows(&new, step.keep.0, dst, step.keep)?;
                    continue;
                }
                held[i] = Some(match held[i].take() {
                    Some((at, t)) => (at, ops::cat(&[&t, &new], 2)?),
                    None => (step.keep.0, new),
                });
            }
        }
        out.map_or_else(|| self.forward(x), Ok)
    }
}

/// What one stage of [`EncoderTrunk::forward_banded`] computes in one band: its output
/// rows `keep` (the rows the bands above did not compute), from its input's rows `input`,
/// whose output band starts at row `out_row0`.
#[derive(Debug, Clone, Copy)]
struct StageStep {
    input: (usize, usize),
    out_row0: usize,
    keep: (usize, usize),
}

/// A stage of the encoder trunk: the 7x7 conv (with its norm and ReLU) or a residual block.
enum TrunkStage<'a> {
    Stem(&'a NormedConv),
    Block(&'a ResidualBlock),
}

impl TrunkStage<'_> {
    fn band(&self, r: &BandRows) -> Option<BandRows> {
        match self {
            Self::Stem(c) => c.band(r),
            Self::Block(b) => b.band(r),
        }
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Stem(c) => c.forward(x, Act::Relu),
            Self::Block(b) => b.forward(x),
        }
    }

    fn stride(&self) -> usize {
        match self {
            Self::Stem(c) => RowConv::of(&c.conv).s,
            Self::Block(b) => RowConv::of(&b.conv1.conv).s,
        }
    }
}

/// What a `MultiBasicEncoder` is built with: the official constructor's arguments and the
/// names its modules carry in the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MultiEncoderSpec {
    /// Output heads per level (2: hidden state and context).
    pub heads: usize,
    /// Channels of every head.
    pub channels: usize,
    /// `norm_fn` of every block: [`Norm::Batch`] (folded) or [`Norm::Instance`].
    pub norm: Norm,
    pub n_downsample: usize,
    /// The head lists, finest first: GREAT-Stereo's `outputs04/08/16`, RAFT-Stereo's
    /// `outputs08/16/32` (the same modules, named after 1/8 resolution upstream).
    pub head_names: [&'static str; 3],
    /// Levels computed (`num_layers`, RAFT-Stereo's n_gru_layers): 2 or 3. The heads of a
    /// level not computed are not loaded (their checkpoint keys are optional).
    pub levels: usize,
}

impl MultiEncoderSpec {
    /// `MultiBasicEncoder(out_channels=[[c]*3, [c]*3], norm_fn="batch", downsample=2)` of the
    /// three GREAT-Stereo networks.
    pub const fn great(c: usize) -> Self {
        Self {
            heads: 2,
            channels: c,
            norm: Norm::Batch,
            n_downsample: 2,
            head_names: ["outputs04", "outputs08", "outputs16"],
            levels: 3,
        }
    }
}

/// `MultiBasicEncoder`: the 7x7 conv and layer1..layer3 (the trunk), then at each of three
/// levels (each half the previous: layer4 and layer5 halve) `heads` output heads, a residual
/// block and a 3x3 conv at the first two levels, a 3x3 conv at the coarsest.
pub struct MultiBasicEncoder {
    trunk: EncoderTrunk,
    /// layer4 (and layer5 with three levels), each halving.
    deeper: Vec<[ResidualBlock; 2]>,
    /// Per level, finest first: per head (residual block, None at the coarsest level; conv).
    outputs: Vec<Vec<(Option<ResidualBlock>, Conv2d)>>,
}

impl MultiBasicEncoder {
    /// GREAT-Stereo's context network: `heads` output heads of `c` channels per level.
    pub fn load(vb: &WeightPath<'_>, heads: usize, c: usize) -> Result<Self> {
        Self::load_spec(
            vb,
            &MultiEncoderSpec {
                heads,
                ..MultiEncoderSpec::great(c)
            },
        )
    }

    pub fn load_spec(vb: &WeightPath<'_>, spec: &MultiEncoderSpec) -> Result<Self> {
        if !(2..=3).contains(&spec.levels) || spec.norm == Norm::None {
            return Err(ModelError::Input(format!(
                "MultiBasicEncoder: {} levels with {:?} are not an official setting",
                spec.levels, spec.norm
            )));
        }
        let norm = spec.norm;
        let trunk = EncoderTrunk::load(vb, norm, spec.n_downsample)?;
        let deeper = (4..spec.levels + 3)
            .map(|i| layer(&vb.pp(format!("layer{i}")), 128, 128, 2, norm))
            .collect::<Result<_>>()?;
        let c = spec.channels;
        let outputs = (0..spec.levels)
            .map(|level| {
                (0..spec.heads)
                    .map(|i| {
                        let p = vb.pp(spec.head_names[level]).pp(i);
                        // the coarsest head is a bare conv, the others Sequential(block, conv)
                        if level == 2 {
                            return Ok((None, Conv2d::square(&p, 128, c, 3, 1, 1, true)?));
                        }
                        Ok((
                            Some(ResidualBlock::load(&p.pp(0), 128, 128, 1, norm)?),
                            Conv2d::square(&p.pp(1), 128, c, 3, 1, 1, true)?,
                        ))
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            trunk,
            deeper,
            outputs,
        })
    }

    /// The 7x7 conv and layer1..layer3: what RAFT-Stereo's shared backbone (`dual_inp`)
    /// returns for both images. Every op is per sample.
    ///
    /// # Shapes
    /// `[N, 3, H, W] -> [N, 128, H/2^n, W/2^n]` (n = n_downsample)
    pub fn trunk(&self, x: &Tensor) -> Result<Tensor> {
        self.trunk.forward(x)
    }

    /// [`MultiBasicEncoder::trunk`] in row bands of its output as `banding` says: the same
    /// bits with the full-resolution maps held a band at a time (BatchNorm trunks; an
    /// InstanceNorm trunk runs its blocks in place).
    pub fn trunk_banded(&self, x: &Tensor, banding: Banding) -> Result<Tensor> {
        self.trunk.forward_banded(x, banding, Banding::Whole)
    }

    /// [`MultiBasicEncoder::trunk`] under `plan`: a BatchNorm trunk in the bands of
    /// `plan.context_trunk`, an InstanceNorm one (RVC) streamed as `plan.instance_trunk`
    /// says. The same bits as the whole trunk.
    pub fn trunk_planned(&self, x: &Tensor, plan: &crate::MemoryPlan) -> Result<Tensor> {
        self.trunk
            .forward_banded(x, plan.context_trunk, plan.instance_trunk)
    }

    /// The input rows `[r0, r1)` of each band of [`MultiBasicEncoder::trunk_banded`] for an
    /// input `h` rows high and `w` wide (empty: it runs whole).
    pub fn trunk_band_inputs(&self, h: usize, w: usize, banding: Banding) -> Vec<(usize, usize)> {
        self.trunk.band_inputs(h, w, banding)
    }

    /// The heads of every level on the trunk's output.
    ///
    /// # Shapes
    /// `[N, 128, h, w]` -> per level (h, h/2, h/4) a list of `heads` `[N, c, ., .]` maps
    pub fn heads(&self, trunk: &Tensor) -> Result<Vec<Vec<Tensor>>> {
        // layer4 / layer5 outputs (the trunk itself is the first level's input).
        let mut deeper: Option<Tensor> = None;
        let mut out = Vec::with_capacity(self.outputs.len());
        for (level, list) in self.outputs.iter().enumerate() {
            if level > 0 {
                deeper = Some(run(
                    &self.deeper[level - 1],
                    deeper.as_ref().unwrap_or(trunk),
                )?);
            }
            let h = deeper.as_ref().unwrap_or(trunk);
            out.push(
                list.iter()
                    .map(|(rb, conv)| match rb {
                        Some(rb) => conv.forward(&rb.forward(h)?),
                        None => conv.forward(h),
                    })
                    .collect::<Result<_>>()?,
            );
        }
        Ok(out)
    }

    /// # Shapes
    /// `[N, 3, H, W]` -> per level (1/4, 1/8, 1/16 with n_downsample 2) a list of `heads`
    /// `[N, c, h, w]` maps
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Vec<Tensor>>> {
        self.heads(&self.trunk(x)?)
    }
}

/// `BasicEncoder(out_channels, norm_fn="instance", downsample)`, the feature network `fnet`
/// of GREAT-RAFT (96 channels) and RAFT-Stereo (256): with downsample 2 a 7x7 conv and
/// layer1 at full resolution, layer2 and layer3 each halving, and a 1x1 output conv (no
/// norm keys anywhere: InstanceNorm has no parameters).
pub struct BasicEncoder {
    trunk: EncoderTrunk,
    conv2: Conv2d,
}

impl BasicEncoder {
    /// `norm` of every block (GREAT-RAFT, RAFT-Stereo: [`Norm::Instance`]), `out` output
    /// channels, downsample 2.
    pub fn load(vb: &WeightPath<'_>, out: usize, norm: Norm) -> Result<Self> {
        Self::load_downsample(vb, out, norm, 2)
    }

    /// [`BasicEncoder::load`] with `n_downsample` halvings (1..=3).
    pub fn load_downsample(
        vb: &WeightPath<'_>,
        out: usize,
        norm: Norm,
        n_downsample: usize,
    ) -> Result<Self> {
        if norm == Norm::None {
            return Err(ModelError::Input(
                "BasicEncoder: norm_fn \"none\" is not used by GREAT-Stereo".into(),
            ));
        }
        Ok(Self {
            trunk: EncoderTrunk::load(vb, norm, n_downsample)?,
            conv2: Conv2d::square(&vb.pp("conv2"), 128, out, 1, 1, 0, true)?,
        })
    }

    /// # Shapes
    /// `[N, 3, H, W] -> [N, out, H/4, W/4]`. Every op is per sample (InstanceNorm included),
    /// so a caller may run images one at a time to bound memory.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv2.forward(&self.trunk.forward(x)?)
    }

    /// How many of the trunk's residual blocks run in place under the lean plan (for
    /// tests: the InstanceNorm blocks with an identity skip).
    pub fn in_place_blocks(&self) -> usize {
        self.trunk
            .layers
            .iter()
            .flatten()
            .filter(|b| !b.conv2_groups.is_empty())
            .count()
    }

    /// Whether the lean plan streams this network's stem resolution in row bands (an
    /// InstanceNorm trunk with layer1's identity blocks), for tests.
    pub fn streams_in_bands(&self) -> bool {
        self.trunk.streams()
    }

    /// [`BasicEncoder::forward`] under `plan`: the lean plan's trunk streams its
    /// full-resolution stage in row bands (`plan.instance_trunk`: one full-resolution map
    /// instead of three) and runs its later InstanceNorm blocks in place; the same bits.
    pub fn forward_planned(&self, x: &Tensor, plan: &crate::MemoryPlan) -> Result<Tensor> {
        if !plan.is_lean() {
            return self.forward(x);
        }
        self.conv2
            .forward(&self.trunk.forward_lean(x, plan.instance_trunk)?)
    }
}
