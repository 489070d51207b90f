//! Feature refiners of the excitive attention volume: `AdaptiveGlobalRefiner`,
//! `GlobalAttentionFeatureEncoder` / `GlobalAttentionFeatureRefiner`, and the
//! `ExcitiveAttentionHourglassEncoder` that aggregates the cost volume, on the 3-D
//! hourglass it shares with IGEV-Stereo ([`Hourglass3d`]).

use crate::attention::{
    FeedForwardLayer, OutlookAttentionLayer, VolumeTransformerBlock, WindowAttentionLayer,
};
use crate::bands::{BandRows, Banding};
use crate::layers::{Act, BasicConv, Conv2d, ConvKind, ConvSpec, ConvTranspose, Norm};
use crate::slabs;
use crate::trace::Trace;
use crate::Result;
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;
use std::ops::Range;

/// Channel attention (`ChannelAttentionEnhancement`, and the `cam_*` part of
/// `AdaptiveGlobalRefiner`): `sigmoid(fc(avg_pool(x)) + fc(max_pool(x)))` per channel, fc =
/// 1x1 conv -> ReLU -> 1x1 conv, no biases.
pub struct ChannelAttention {
    fc0: Conv2d,
    fc2: Conv2d,
}

impl ChannelAttention {
    /// The two convs at `fc0` and `fc2`, `c -> hidden -> c`.
    pub fn load_parts(
        fc0: &WeightPath<'_>,
        fc2: &WeightPath<'_>,
        c: usize,
        hidden: usize,
    ) -> Result<Self> {
        Ok(Self {
            fc0: Conv2d::square(fc0, c, hidden, 1, 1, 0, false)?,
            fc2: Conv2d::square(fc2, hidden, c, 1, 1, 0, false)?,
        })
    }

    /// `ChannelAttentionEnhancement(c)` (ratio 16): keys `fc.0`, `fc.2`.
    pub fn enhancement(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        let fc = vb.pp("fc");
        Self::load_parts(&fc.pp(0), &fc.pp(2), c, c / 16)
    }

    fn fc(&self, pooled: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc0.forward_act(pooled, Act::Relu)?)
    }

    /// # Shapes
    /// `[N, C, H, W] -> [N, C, 1, 1]` (the weights; the caller multiplies)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut a = self.fc(&ops::adaptive_avg_pool1(x)?)?;
        ops::add_(&mut a, &self.fc(&ops::adaptive_max_pool1(x)?)?)?;
        ops::sigmoid_(&mut a);
        Ok(a)
    }
}

/// Spatial attention (`SpatialAttentionExtractor`, and the `sam_conv` part of
/// `AdaptiveGlobalRefiner`): `sigmoid(conv7x7([mean_c(x), max_c(x)]))`, no bias.
pub struct SpatialAttention {
    conv: Conv2d,
}

impl SpatialAttention {
    /// The 2 -> 1 7x7 conv at `vb` (`samconv` / `sam_conv`).
    pub fn load(vb: &WeightPath<'_>) -> Result<Self> {
        Ok(Self {
            conv: Conv2d::square(vb, 2, 1, 7, 1, 3, false)?,
        })
    }

    /// # Shapes
    /// `[N, C, H, W] -> [N, 1, H, W]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let pooled = ops::cat(&[&ops::mean_axis(x, 1)?, &ops::max_axis(x, 1)?], 1)?;
        self.conv.forward_act(&pooled, Act::Sigmoid)
    }
}

/// `AdaptiveGlobalRefiner(c)`: channel attention, then a spatial mask choosing between a
/// 3x3 and a 5x5 branch, then a residual fusion.
pub struct AdaptiveGlobalRefiner {
    pre_channel_agg: Conv2d,
    sam: SpatialAttention,
    cam: ChannelAttention,
    small_reception_conv: BasicConv,
    large_repcetion_conv: BasicConv,
    final_fusion0: BasicConv,
    final_fusion1: Conv2d,
}

impl AdaptiveGlobalRefiner {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        let cam = vb.pp("cam_conv");
        Ok(Self {
            pre_channel_agg: Conv2d::square(&vb.pp("pre_channel_agg").pp(0), c, c, 3, 1, 1, true)?,
            sam: SpatialAttention::load(&vb.pp("sam_conv"))?,
            cam: ChannelAttention::load_parts(&cam.pp(0), &cam.pp(2), c, c / 4)?,
            small_reception_conv: BasicConv::in2d(&vb.pp("small_reception_conv"), c, c, 3, 1, 1)?,
            large_repcetion_conv: BasicConv::in2d(&vb.pp("large_repcetion_conv"), c, c, 5, 1, 2)?,
            final_fusion0: BasicConv::in2d(&vb.pp("final_fusion").pp(0), c, c, 3, 1, 1)?,
            final_fusion1: Conv2d::square(&vb.pp("final_fusion").pp(1), c, c, 1, 1, 0, true)?,
        })
    }

    /// One image at a time (every op is per sample, InstanceNorm and the channel
    /// attention's pooling included: the same bits), so that a pair's maps are held for
    /// one image.
    ///
    /// # Shapes
    /// `[N, C, H, W] -> [N, C, H, W]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        if n == 1 {
            return self.forward_one(x);
        }
        let mut out: Option<Tensor> = None;
        for i in 0..n {
            let y = self.forward_one(&ops::narrow(x, 0, i, 1)?)?;
            let o = match &mut out {
                Some(o) => o,
                None => {
                    let mut shape = y.shape().to_vec();
                    shape[0] = n;
                    out.insert(Tensor::zeros(&shape))
                }
            };
            let len = y.len();
            o.data_mut()[i * len..(i + 1) * len].copy_from_slice(y.data());
        }
        out.ok_or_else(|| crate::ModelError::Input("AdaptiveGlobalRefiner: no images".into()))
    }

    /// # Shapes
    /// `[1, C, H, W] -> [1, C, H, W]`
    fn forward_one(&self, x: &Tensor) -> Result<Tensor> {
        let mut f = self.pre_channel_agg.forward(x)?;
        crate::layers::instance_norm_act_(&mut f, crate::layers::Act::Relu)?;
        let cam = self.cam.forward(&f)?;
        ops::mul_(&mut f, &cam)?;
        let mask = self.sam.forward(&f)?;
        let small = self.small_reception_conv.forward(&f)?;
        let large = self.large_repcetion_conv.forward(&f)?;
        drop(f);
        // refined = small * m + large * (1 - m), then + residual (mixed + x: the bits of
        // x + mixed)
        let mut mixed = small;
        great_volume::selective_mix(&mut mixed, &large, &mask)?;
        drop(large);
        ops::add_(&mut mixed, x)?;
        let y = self.final_fusion0.forward(&mixed)?;
        drop(mixed);
        self.final_fusion1.forward(&y)
    }
}

/// `GlobalAttentionFeatureEncoder`: channel squeeze, outlook self-attention, then window
/// and shifted-window self-attention, each followed by a conv feed-forward.
pub struct GlobalAttentionFeatureEncoder {
    channels_agg0: BasicConv,
    channels_agg1: Conv2d,
    /// Public so the block tests (tests/blocks.rs) can run these layers exactly
    /// as this encoder builds them.
    pub outlook_self_attn: OutlookAttentionLayer,
    outlook_self_ffn: FeedForwardLayer,
    pub win_self_attn: WindowAttentionLayer,
    win_self_ffn: FeedForwardLayer,
    pub swin_self_attn: WindowAttentionLayer,
    swin_self_ffn: FeedForwardLayer,
    cv: usize,
    splits: usize,
}

impl GlobalAttentionFeatureEncoder {
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        cv: usize,
        splits: usize,
        k: usize,
        pad: usize,
    ) -> Result<Self> {
        let agg = vb.pp("channels_agg");
        Ok(Self {
            channels_agg0: BasicConv::bn2d(&agg.pp(0), cin, cin / 2, 1, 1, 0)?,
            channels_agg1: Conv2d::square(&agg.pp(1), cin / 2, cv, 1, 1, 0, true)?,
            outlook_self_attn: OutlookAttentionLayer::load(
                &vb.pp("outlook_self_attn"),
                cv,
                k,
                pad,
                true,
            )?,
            outlook_self_ffn: FeedForwardLayer::load(&vb.pp("outlook_self_ffn"), cv)?,
            win_self_attn: WindowAttentionLayer::load(&vb.pp("win_self_attn"), cv)?,
            win_self_ffn: FeedForwardLayer::load(&vb.pp("win_self_ffn"), cv)?,
            swin_self_attn: WindowAttentionLayer::load(&vb.pp("swin_self_attn"), cv)?,
            swin_self_ffn: FeedForwardLayer::load(&vb.pp("swin_self_ffn"), cv)?,
            cv,
            splits,
        })
    }

    /// # Shapes
    /// `[N, Cin, H, W] -> [N, cv, H, W]`
    pub fn forward(&self, x: &Tensor, trace: &mut Trace, name: &str) -> Result<Tensor> {
        let mut f = self
            .channels_agg1
            .forward(&self.channels_agg0.forward(x)?)?;
        trace.put(format!("{name}.channels_agg"), &f);
        let u = match trace.plan().cost_volume {
            // A quarter of the plan's rows: a band's outlook logits are k^4 floats per
            // pixel (2401 at the 1/4 level's k = 7).
            Banding::Rows(rows) if !trace.enabled() => self
                .outlook_self_attn
                .forward_banded(&f, (rows / 4).max(1))?,
            _ => self.outlook_self_attn.forward(&f)?,
        };
        trace.put(format!("{name}.outlook_self_attn"), &u);
        ops::add_(&mut f, &u)?;
        let u = self.outlook_self_ffn.forward(&f)?;
        trace.put(format!("{name}.outlook_self_ffn"), &u);
        ops::add_(&mut f, &u)?;
        let (_, _, h, w) = f.dims4("GlobalAttentionFeatureEncoder")?;
        let pos = ops::sine_position_embedding(self.cv, h, w)?;
        trace.put(format!("{name}.feature_pos"), &pos);
        ops::add_(&mut f, &pos)?;
        for (attn, ffn, shift, an, fname) in [
            (
                &self.win_self_attn,
                &self.win_self_ffn,
                false,
                "win_self_attn",
                "win_self_ffn",
            ),
            (
                &self.swin_self_attn,
                &self.swin_self_ffn,
                true,
                "swin_self_attn",
                "swin_self_ffn",
            ),
        ] {
            let u = attn.forward(&f, &f, self.splits, shift)?;
            trace.put(format!("{name}.{an}"), &u);
            ops::add_(&mut f, &u)?;
            let u = ffn.forward(&f)?;
            trace.put(format!("{name}.{fname}"), &u);
            ops::add_(&mut f, &u)?;
        }
        Ok(f)
    }
}

/// `GlobalAttentionFeatureRefiner(8)`: one encoder per feature level (1/4 ... 1/32).
pub struct GlobalAttentionFeatureRefiner {
    /// feature_encoder_4, _8, _16, _32.
    pub encoders: [GlobalAttentionFeatureEncoder; 4],
}

impl GlobalAttentionFeatureRefiner {
    pub fn load(vb: &WeightPath<'_>, cv: usize) -> Result<Self> {
        Ok(Self {
            encoders: [
                GlobalAttentionFeatureEncoder::load(&vb.pp("feature_encoder_4"), 96, cv, 8, 7, 3)?,
                GlobalAttentionFeatureEncoder::load(
                    &vb.pp("feature_encoder_8"),
                    64,
                    cv * 2,
                    4,
                    5,
                    2,
                )?,
                GlobalAttentionFeatureEncoder::load(
                    &vb.pp("feature_encoder_16"),
                    192,
                    cv * 4,
                    2,
                    3,
                    1,
                )?,
                GlobalAttentionFeatureEncoder::load(
                    &vb.pp("feature_encoder_32"),
                    160,
                    cv * 6,
                    1,
                    3,
                    1,
                )?,
            ],
        })
    }

    /// # Shapes
    /// features `[[N,96,H/4,W/4], [N,64,..], [N,192,..], [N,160,..]]` ->
    /// `[[N,8,..], [N,16,..], [N,32,..], [N,48,..]]`
    pub fn forward(&self, feats: &[Tensor], trace: &mut Trace) -> Result<Vec<Tensor>> {
        let names = [
            "eav.gcr.enc4",
            "eav.gcr.enc8",
            "eav.gcr.enc16",
            "eav.gcr.enc32",
        ];
        self.encoders
            .iter()
            .zip(feats)
            .zip(names)
            .map(|((e, f), n)| e.forward(f, trace, n))
            .collect()
    }
}

/// `convs` in order on `x`, each input dropped once the next layer has read it.
fn seq(convs: &[BasicConv], x: Tensor) -> Result<Tensor> {
    let mut h = x;
    for c in convs {
        h = c.forward(&h)?;
    }
    Ok(h)
}

/// [`seq`] on an input the caller keeps.
fn seq_from(convs: &[BasicConv], x: &Tensor) -> Result<Tensor> {
    match convs.split_first() {
        Some((first, rest)) => seq(rest, first.forward(x)?),
        None => Ok(x.clone()),
    }
}

/// The rows [`seq`] makes of a slab.
fn seq_band(convs: &[BasicConv], b: BandRows) -> Option<BandRows> {
    convs.iter().try_fold(b, |b, c| c.band(b))
}

/// All rows of a `[N, C, D, H, W]` volume.
fn all_rows(x: &Tensor) -> Range<usize> {
    0..x.shape().get(3).copied().unwrap_or(0)
}

/// The 3-D hourglass both IGEV-Stereo's `hourglass(c)` and GREAT's
/// `ExcitiveAttentionHourglassEncoder(c)` are built on (the same modules under the same
/// names): `conv1` / `conv2` / `conv3` (stride-2 3x3x3 then 3x3x3, to 2c, 4c, 6c channels),
/// `conv3_up` / `conv2_up` (deconvolutions), `agg_0` / `agg_1` (1x1x1 then two 3x3x3 over
/// the concat of the deconvolution and the skip), `conv1_up` (deconvolution to 8 channels,
/// bn=False, relu=False). The two networks differ only in how each stage is excited by the
/// image features of its resolution, which the caller supplies: `excite(i, y, rows)` is
/// stage i's excitation (feature level [`HOURGLASS_STAGE_LEVELS`]`[i]`) of `y`, which holds
/// the rows `rows` (along H) of the stage's resolution.
pub struct Hourglass3d {
    conv1: Vec<BasicConv>,
    conv2: Vec<BasicConv>,
    conv3: Vec<BasicConv>,
    conv3_up: BasicConv,
    conv2_up: BasicConv,
    conv1_up: ConvTranspose,
    agg_0: Vec<BasicConv>,
    agg_1: Vec<BasicConv>,
}

/// The feature level (0 = 1/4 ... 3 = 1/32) of each excited stage of [`Hourglass3d`], in
/// order: after conv1, conv2, conv3, agg_0, agg_1.
pub const HOURGLASS_STAGE_LEVELS: [usize; 5] = [1, 2, 3, 2, 1];

/// Trace names of a hourglass: the module (`cost_agg`, `eav.agg`) and its stages'
/// excitation modules.
pub struct HourglassNames<'a> {
    pub name: &'a str,
    pub stages: &'a [&'a str; 5],
}

impl HourglassNames<'_> {
    /// Stage i's excitation of `y` (rows `rows`), traced under its module name.
    fn excite(
        &self,
        excite: &impl Fn(usize, Tensor, Range<usize>) -> Result<Tensor>,
        i: usize,
        y: Tensor,
        rows: Range<usize>,
        trace: &mut Trace,
    ) -> Result<Tensor> {
        let y = excite(i, y, rows)?;
        trace.put(format!("{}.{}", self.name, self.stages[i]), &y);
        Ok(y)
    }
}

impl Hourglass3d {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        let k3 = ConvSpec::cube(3, 1, 1);
        let k3s2 = ConvSpec::cube(3, 2, 1);
        let k1 = ConvSpec::cube(1, 1, 0);
        let pair = |name: &str, cin: usize, cout: usize| -> Result<Vec<BasicConv>> {
            let p = vb.pp(name);
            Ok(vec![
                BasicConv::bn3d(&p.pp(0), cin, cout, k3s2)?,
                BasicConv::bn3d(&p.pp(1), cout, cout, k3)?,
            ])
        };
        let agg = |name: &str, cin: usize, cout: usize| -> Result<Vec<BasicConv>> {
            let p = vb.pp(name);
            Ok(vec![
                BasicConv::bn3d(&p.pp(0), cin, cout, k1)?,
                BasicConv::bn3d(&p.pp(1), cout, cout, k3)?,
                BasicConv::bn3d(&p.pp(2), cout, cout, k3)?,
            ])
        };
        let up = |name: &str, cin: usize, cout: usize| {
            BasicConv::load(
                &vb.pp(name),
                cin,
                cout,
                ConvKind::Deconv3d,
                ConvSpec::cube(4, 2, 1),
                Norm::Batch,
                true,
            )
        };
        Ok(Self {
            conv1: pair("conv1", c, 2 * c)?,
            conv2: pair("conv2", 2 * c, 4 * c)?,
            conv3: pair("conv3", 4 * c, 6 * c)?,
            conv3_up: up("conv3_up", 6 * c, 4 * c)?,
            conv2_up: up("conv2_up", 4 * c, 2 * c)?,
            // bn=False, relu=False: its BatchNorm keys exist in checkpoints but are unused.
            conv1_up: ConvTranspose::load(&vb.pp("conv1_up").pp("conv"), 2 * c, 8, true, false)?,
            agg_0: agg("agg_0", 8 * c, 4 * c)?,
            agg_1: agg("agg_1", 4 * c, 2 * c)?,
        })
    }

    /// `conv1` before its excitation.
    ///
    /// # Shapes
    /// x `[N, c, D, H, W]` -> `[N, 2c, D/2, H/2, W/2]`
    pub fn down(&self, x: Tensor) -> Result<Tensor> {
        seq(&self.conv1, x)
    }

    /// The rows [`Hourglass3d::down`] makes of a slab.
    pub fn down_band(&self, b: BandRows) -> Option<BandRows> {
        seq_band(&self.conv1, b)
    }

    /// conv2, conv3, conv3_up and agg_0, with the excitations of stages 1, 2, 3, on whole
    /// maps: the hourglass's coarse half (1/8 and 1/16 of the volume's size and less).
    ///
    /// # Shapes
    /// conv1 (excited) `[N, 2c, D/2, H/2, W/2]` -> agg_0 (excited) `[N, 4c, D/4, H/4, W/4]`
    fn middle(
        &self,
        conv1: &Tensor,
        excite: &impl Fn(usize, Tensor, Range<usize>) -> Result<Tensor>,
        trace: &mut Trace,
        names: &HourglassNames<'_>,
    ) -> Result<Tensor> {
        let name = names.name;
        let conv2 = seq_from(&self.conv2, conv1)?;
        trace.put(format!("{name}.conv2"), &conv2);
        let rows = all_rows(&conv2);
        let conv2 = names.excite(excite, 1, conv2, rows, trace)?;
        let conv3 = seq_from(&self.conv3, &conv2)?;
        trace.put(format!("{name}.conv3"), &conv3);
        let rows = all_rows(&conv3);
        let conv3 = names.excite(excite, 2, conv3, rows, trace)?;
        let conv3_up = self.conv3_up.forward(&conv3)?;
        drop(conv3);
        trace.put(format!("{name}.conv3_up"), &conv3_up);
        let cat = ops::cat(&[&conv3_up, &conv2], 1)?;
        drop((conv3_up, conv2));
        let agg0 = seq(&self.agg_0, cat)?;
        trace.put(format!("{name}.agg_0"), &agg0);
        let rows = all_rows(&agg0);
        names.excite(excite, 3, agg0, rows, trace)
    }

    /// agg_1 of the concat of conv2_up (`up`) and conv1, before its excitation; both
    /// dropped once concatenated.
    fn agg1(&self, up: Tensor, conv1: Tensor) -> Result<Tensor> {
        let cat = ops::cat(&[&up, &conv1], 1)?;
        drop((up, conv1));
        seq(&self.agg_1, cat)
    }

    /// The whole hourglass on whole maps; `x` is dropped once read.
    ///
    /// # Shapes
    /// x `[N, c, D, H, W]` (D, H, W multiples of 8) -> `[N, 8, D, H, W]`
    pub fn forward(
        &self,
        x: Tensor,
        excite: impl Fn(usize, Tensor, Range<usize>) -> Result<Tensor>,
        trace: &mut Trace,
        names: &HourglassNames<'_>,
    ) -> Result<Tensor> {
        let conv1 = self.down(x)?;
        trace.put(format!("{}.conv1", names.name), &conv1);
        let rows = all_rows(&conv1);
        let conv1 = names.excite(&excite, 0, conv1, rows, trace)?;
        self.forward_from_conv1(conv1, excite, trace, names)
    }

    /// The hourglass after its first stage, on whole maps, each map dropped once read:
    /// what it holds at most is the output and agg_1 (a quarter of its size), or conv1,
    /// conv2_up and their concat (one output's size), so computing the rest in slabs
    /// would save no memory (the lean plan computes conv1 in slabs).
    ///
    /// # Shapes
    /// conv1 (excited) `[N, 2c, D/2, H/2, W/2]` -> `[N, 8, D, H, W]`
    pub fn forward_from_conv1(
        &self,
        conv1: Tensor,
        excite: impl Fn(usize, Tensor, Range<usize>) -> Result<Tensor>,
        trace: &mut Trace,
        names: &HourglassNames<'_>,
    ) -> Result<Tensor> {
        let name = names.name;
        let agg0 = self.middle(&conv1, &excite, trace, names)?;
        let conv2_up = self.conv2_up.forward(&agg0)?;
        drop(agg0);
        trace.put(format!("{name}.conv2_up"), &conv2_up);
        let agg1 = self.agg1(conv2_up, conv1)?;
        trace.put(format!("{name}.agg_1"), &agg1);
        let rows = all_rows(&agg1);
        let agg1 = names.excite(&excite, 4, agg1, rows, trace)?;
        let conv = self.conv1_up.forward(&agg1)?;
        trace.put(format!("{name}.conv1_up"), &conv);
        Ok(conv)
    }
}

/// `ExcitiveAttentionHourglassEncoder(c)`: a `conv0` stage, then the [`Hourglass3d`], every
/// stage excited by volume attention against the refined context features of the same
/// resolution.
pub struct ExcitiveAttentionHourglassEncoder {
    conv0: BasicConv,
    hourglass: Hourglass3d,
    feature_attn_4: VolumeTransformerBlock,
    /// feature_attn_8, _16, _32, _up_16, _up_8 (the hourglass' stages, in order).
    stage_attn: Vec<VolumeTransformerBlock>,
}

/// The excitation module names of GREAT's hourglass stages.
const FEATURE_ATTN: [&str; 5] = [
    "feature_attn_8",
    "feature_attn_16",
    "feature_attn_32",
    "feature_attn_up_16",
    "feature_attn_up_8",
];

const EAV_AGG: HourglassNames<'static> = HourglassNames {
    name: "eav.agg",
    stages: &FEATURE_ATTN,
};

impl ExcitiveAttentionHourglassEncoder {
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        let vt = |name: &str, ch: usize| VolumeTransformerBlock::load(&vb.pp(name), ch);
        let stage_channels = [2 * c, 4 * c, 6 * c, 4 * c, 2 * c];
        Ok(Self {
            conv0: BasicConv::bn3d(&vb.pp("conv0"), c, c, ConvSpec::cube(3, 1, 1))?,
            hourglass: Hourglass3d::load(vb, c)?,
            feature_attn_4: vt("feature_attn_4", c)?,
            stage_attn: (0..5)
                .map(|i| vt(FEATURE_ATTN[i], stage_channels[i]))
                .collect::<Result<_>>()?,
        })
    }

    /// The hourglass stages' volume attention, on the rows `rows` of the context features.
    fn excite<'a>(
        &'a self,
        ctx: &'a [Tensor],
    ) -> impl Fn(usize, Tensor, Range<usize>) -> Result<Tensor> + 'a {
        move |i, y, rows| {
            let feats = slabs::take_rows(&ctx[HOURGLASS_STAGE_LEVELS[i]], rows)?;
            self.stage_attn[i].forward(&y, &feats)
        }
    }

    /// conv0, feature_attn_4, the hourglass's conv1 and its excitation, on the rows `rows`
    /// of the volume (all of it, or a slab).
    ///
    /// # Shapes
    /// x `[N, c, D, h, W]` -> `[N, 2c, D/2, h/2, W/2]`
    pub fn to_conv1(&self, x: Tensor, ctx: &[Tensor], rows: Range<usize>) -> Result<Tensor> {
        let conv0 = self.conv0.forward(&x)?;
        drop(x);
        let excited = self
            .feature_attn_4
            .forward(&conv0, &*slabs::take_rows(&ctx[0], rows.clone())?)?;
        drop(conv0);
        let conv1 = self.hourglass.down(excited)?;
        let half = rows.start / 2..rows.end / 2;
        self.excite(ctx)(0, conv1, half)
    }

    /// The rows [`ExcitiveAttentionHourglassEncoder::to_conv1`] makes of a slab.
    pub fn to_conv1_band(&self, b: BandRows) -> Option<BandRows> {
        self.hourglass.down_band(self.conv0.band(b)?)
    }

    /// # Shapes
    /// x `[N, c, D, H, W]` (dropped once read), ctx = refined context features at
    /// 1/4..1/32 -> (volume `[N, 8, D, H, W]`, probability `[N, D, H, W]`)
    pub fn forward(
        &self,
        x: Tensor,
        ctx: &[Tensor],
        trace: &mut Trace,
    ) -> Result<(Tensor, Tensor)> {
        let conv0 = self.conv0.forward(&x)?;
        drop(x);
        trace.put("eav.agg.conv0", &conv0);
        let excited = self.feature_attn_4.forward(&conv0, &ctx[0])?;
        drop(conv0);
        trace.put("eav.agg.feature_attn_4", &excited);
        let conv = self
            .hourglass
            .forward(excited, self.excite(ctx), trace, &EAV_AGG)?;
        let prob = excitive_probability(&conv, &ctx[0])?;
        Ok((conv, prob))
    }

    /// The hourglass from conv1 (of [`ExcitiveAttentionHourglassEncoder::to_conv1`]) on
    /// whole maps ([`Hourglass3d::forward_from_conv1`]) and the probability.
    ///
    /// # Shapes
    /// conv1 `[N, 2c, D/2, H/2, W/2]` -> (volume `[N, 8, D, H, W]`, probability `[N, D, H, W]`)
    pub fn forward_from_conv1(
        &self,
        conv1: Tensor,
        ctx: &[Tensor],
        trace: &mut Trace,
    ) -> Result<(Tensor, Tensor)> {
        let conv = self
            .hourglass
            .forward_from_conv1(conv1, self.excite(ctx), trace, &EAV_AGG)?;
        let prob = excitive_probability(&conv, &ctx[0])?;
        Ok((conv, prob))
    }
}

/// softmax over d of sum_c vol[c, d] * ctx[c] * 8^-0.5, then +1e-6 and renormalised.
///
/// # Shapes
/// vol `[N, C, D, H, W]`, ctx `[N, C, H, W]` -> `[N, D, H, W]`
pub fn excitive_probability(vol: &Tensor, ctx: &Tensor) -> Result<Tensor> {
    use rayon::prelude::*;
    /// Pixels per work item: the sums over channels run across them (contiguous runs).
    const PIXELS: usize = 16;
    let (n, c, d, h, w) = vol.dims5("excitive_probability")?;
    ctx.expect_shape("excitive_probability", &[n, c, h, w])?;
    let hw = h * w;
    let scale = 8f32.powf(-0.5);
    let (v, x) = (vol.data(), ctx.data());
    // Pixel-major [N, H*W, D] first, each pixel's softmax contiguous; each pixel's
    // operations are the serial loop's (sum over c in order, then the scale), so the
    // same bits for any thread count.
    let mut by_pixel = vec![0f32; n * hw * d];
    by_pixel
        .par_chunks_mut(PIXELS * d)
        .enumerate()
        .for_each(|(item, o)| {
            let first = item * PIXELS;
            let mut acc = [0f32; PIXELS];
            let pixels = o.len() / d;
            // A chunk may straddle two images: walk it pixel run by pixel run.
            let mut done = 0;
            while done < pixels {
                let g = first + done;
                let (b, p) = (g / hw, g % hw);
                let run = (pixels - done).min(hw - p);
                for di in 0..d {
                    acc[..run].fill(0.0);
                    for ci in 0..c {
                        let vr = &v[((b * c + ci) * d + di) * hw + p..][..run];
                        let xr = &x[(b * c + ci) * hw + p..][..run];
                        for ((a, &vv), &xx) in acc.iter_mut().zip(vr).zip(xr) {
                            *a += vv * xx;
                        }
                    }
                    for (l, a) in acc[..run].iter().enumerate() {
                        o[(done + l) * d + di] = a * scale;
                    }
                }
                done += run;
            }
            for col in o.chunks_exact_mut(d) {
                ops::softmax_slice(col, Some(crate::attention::SINK_EPS));
            }
        });
    let by_pixel = Tensor::new(&[n, h, w, d], by_pixel)?;
    Ok(ops::permute(&by_pixel, &[0, 3, 1, 2])?)
}
