//! The matching stage every GREAT network runs on its 1/4 features (Spatial Attention by
//! `AdaptiveGlobalRefiner`, Matching Attention by the `TransformerFeatureRefiner`), and the
//! excitive attention volume of GREAT-IGEV and GREAT-Selective (`ExcitiveAttentionVolume`
//! of cost_volumes.py: concat volume, Volume Attention hourglass, initial disparity), and
//! the geometry encoding volume of IGEV-Stereo and Selective-IGEV (their igev_stereo.py:
//! group-wise correlation, FeatureAtt hourglass, initial disparity).

use crate::attention::TransformerBlock;
use crate::features::{split_pair, CostVolume};
use crate::layers::{Act, BasicConv, Conv2d, Conv3d, ConvKind, ConvSpec, DepthSlicedConv3d, Norm};
use crate::refiners::{
    AdaptiveGlobalRefiner, ExcitiveAttentionHourglassEncoder, GlobalAttentionFeatureRefiner,
    Hourglass3d, HOURGLASS_STAGE_LEVELS,
};
use crate::trace::Trace;
use crate::Result;
use great_tensor::{ops, Tensor};
use great_volume::{put_depth_slice, ConcatVolumeConv};
use great_weights::WeightPath;

/// `global_spatial_refiner` + `matching_pos` + `global_matching_refiner` (a
/// `TransformerFeatureRefiner(c, 1, 4)`): both images are refined by the same
/// `AdaptiveGlobalRefiner`, get the sine position embedding, and go through four
/// bi-directional cross-attention blocks.
pub struct MatchingAttention {
    global_spatial_refiner: AdaptiveGlobalRefiner,
    refinements: Vec<TransformerBlock>,
}

impl MatchingAttention {
    /// `vb` is the module holding `global_spatial_refiner` and `global_matching_refiner`
    /// (the model root in GREAT-RAFT, `excitive_attention_volume` in IGEV / Selective).
    pub fn load(vb: &WeightPath<'_>, c: usize) -> Result<Self> {
        Ok(Self {
            global_spatial_refiner: AdaptiveGlobalRefiner::load(
                &vb.pp("global_spatial_refiner"),
                c,
            )?,
            refinements: (1..=4)
                .map(|i| {
                    TransformerBlock::load(
                        &vb.pp("global_matching_refiner")
                            .pp(format!("refinement_{i}")),
                        c,
                    )
                })
                .collect::<Result<_>>()?,
        })
    }

    /// `global_matching_refiner` alone (`TransformerFeatureRefiner(c, 1, 4)`): the four
    /// cross-attention blocks on a left/right pair.
    ///
    /// # Shapes
    /// pair `[2, C, H, W]` -> `[2, C, H, W]`
    pub fn refine(&self, pair: &Tensor) -> Result<Tensor> {
        let mut m = self.refinements[0].forward(pair)?;
        for blk in &self.refinements[1..] {
            m = blk.forward(&m)?;
        }
        Ok(m)
    }

    /// Trace names are `{name}.global_spatial_refiner`, `{name}.matching_pos`,
    /// `{name}.global_matching_refiner.refinement_{i}` (`name` empty: no prefix).
    ///
    /// # Shapes
    /// pair = cat([left, right], batch) `[2, C, H, W]` -> (match_left, match_right), each
    /// `[1, C, H, W]`
    pub fn forward(
        &self,
        pair: &Tensor,
        trace: &mut Trace,
        name: &str,
    ) -> Result<(Tensor, Tensor)> {
        let n = |s: &str| {
            if name.is_empty() {
                s.to_string()
            } else {
                format!("{name}.{s}")
            }
        };
        let mut m = self.global_spatial_refiner.forward(pair)?;
        trace.put_pair(&n("global_spatial_refiner"), &m)?;
        let (_, c, h, w) = m.dims4("MatchingAttention")?;
        let pos = ops::sine_position_embedding(c, h, w)?;
        trace.put(n("matching_pos"), &pos);
        trace.put(n("matching_pos.left"), &pos);
        trace.put(n("matching_pos.right"), &pos);
        ops::add_(&mut m, &pos)?;
        for (i, blk) in self.refinements.iter().enumerate() {
            m = blk.forward(&m)?;
            trace.put_pair(
                &n(&format!("global_matching_refiner.refinement_{}", i + 1)),
                &m,
            )?;
        }
        split_pair(&m, "matching attention")
    }
}

/// sum over d of d * prob[d].
///
/// # Shapes
/// `[N, D, H, W] -> [N, 1, H, W]`
pub fn disparity_regression(prob: &Tensor) -> Result<Tensor> {
    let (n, d, h, w) = prob.dims4("disparity_regression")?;
    let hw = h * w;
    let mut out = Tensor::zeros(&[n, 1, h, w]);
    for b in 0..n {
        for p in 0..hw {
            let mut s = 0f32;
            for di in 0..d {
                s += prob.data()[(b * d + di) * hw + p] * di as f32;
            }
            out.data_mut()[b * hw + p] = s;
        }
    }
    Ok(out)
}

/// What a cost volume hands the lookup: the matching features (for the local all-pairs
/// volume), the aggregated volume and the initial disparity, all at 1/4.
pub struct LookupVolumes {
    pub match_left: Tensor,
    pub match_right: Tensor,
    /// `[1, 8, D, H, W]`
    pub volume: Tensor,
    /// `[1, 1, H, W]`
    pub init_disp: Tensor,
}

/// A `BasicConv(is_3d=True, kernel 3, stride 1, padding 1)` of the concat-volume stems
/// (BatchNorm folded, its LeakyReLU applied by the caller), run by depth slices.
fn sliced_stem(vb: &WeightPath<'_>, cin: usize, cout: usize) -> Result<DepthSlicedConv3d> {
    let one = (1, 1, 1);
    let conv = Conv3d::load(&vb.pp("conv"), cin, cout, (3, 3, 3), one, one, false)?;
    DepthSlicedConv3d::from_conv3d(&conv.fold_bn(&vb.pp("bn"))?)
}

/// The excitive attention volume (`ExcitiveAttentionVolume(96, max_disp, 8)`).
pub struct ExcitiveAttentionVolume {
    matching: MatchingAttention,
    global_context_refiner: GlobalAttentionFeatureRefiner,
    cc_stem0: Conv3d,
    /// 3x3x3 96 -> 48 (BatchNorm folded, LeakyReLU applied by the caller), by depth slices.
    cc_stem1: DepthSlicedConv3d,
    /// 3x3x3 48 -> 8 (BatchNorm folded, LeakyReLU applied by the caller), fed cc_stem.1's
    /// slices as they come.
    cc_stem2: DepthSlicedConv3d,
    feat_stem0: BasicConv,
    feat_stem1: Conv2d,
    fuse_stem: BasicConv,
    eav_agg: ExcitiveAttentionHourglassEncoder,
    disparities: usize,
}

impl ExcitiveAttentionVolume {
    /// `c` matching channels (96), `max_disp` at full resolution, `groups` volume channels (8).
    pub fn load_module(
        vb: &WeightPath<'_>,
        c: usize,
        max_disp: usize,
        groups: usize,
    ) -> Result<Self> {
        let cc = vb.pp("cc_stem");
        let cc_stem0 = Conv3d::load(
            &cc.pp(0).pp("conv"),
            2 * c,
            c,
            (1, 3, 3),
            (1, 1, 1),
            (0, 1, 1),
            false,
        )?
        .fold_bn(&cc.pp(0).pp("bn"))?;
        Ok(Self {
            matching: MatchingAttention::load(vb, c)?,
            global_context_refiner: GlobalAttentionFeatureRefiner::load(
                &vb.pp("global_context_refiner"),
                groups,
            )?,
            cc_stem0,
            cc_stem1: sliced_stem(&cc.pp(1), c, c / 2)?,
            cc_stem2: sliced_stem(&cc.pp(2), c / 2, groups)?,
            feat_stem0: BasicConv::bn2d(&vb.pp("feat_stem").pp(0), groups, groups, 3, 1, 1)?,
            feat_stem1: Conv2d::square(&vb.pp("feat_stem").pp(1), groups, groups, 1, 1, 0, false)?,
            fuse_stem: BasicConv::load(
                &vb.pp("fuse_stem"),
                groups,
                groups,
                ConvKind::Conv3d,
                ConvSpec {
                    k: (1, 5, 5),
                    stride: (1, 1, 1),
                    padding: (0, 2, 2),
                },
                Norm::Batch,
                true,
            )?,
            eav_agg: ExcitiveAttentionHourglassEncoder::load(&vb.pp("eav_agg"), groups)?,
            disparities: max_disp / 4,
        })
    }
}

impl CostVolume for ExcitiveAttentionVolume {
    const STAGE: &'static str = "excitive hourglass";

    /// `excitive_attention_volume(96, max_disp, 8)` under the model root.
    fn load(root: &WeightPath<'_>, max_disp: usize) -> Result<Self> {
        Self::load_module(&root.pp("excitive_attention_volume"), 96, max_disp, 8)
    }

    /// # Shapes
    /// feat0_pair: the left/right 1/4 features on the batch axis `[2, 96, H/4, W/4]`;
    /// `left_feats` the left features at 1/4 .. 1/32.
    fn forward(
        &self,
        feat0_pair: &Tensor,
        left_feats: &[Tensor],
        trace: &mut Trace,
    ) -> Result<LookupVolumes> {
        let (match_left, match_right) = self.matching.forward(feat0_pair, trace, "eav")?;
        trace.lap("matching attention");
        let ctx = self.global_context_refiner.forward(left_feats, trace)?;
        trace.lap("context attention");
        for (i, t) in ctx.iter().enumerate() {
            trace.put(format!("eav.context_left.{i}"), t);
        }

        // cc_stem.0 (factorised, one disparity slice at a time) feeds cc_stem.1 slice by
        // slice, and cc_stem.1 feeds cc_stem.2 the same way: none of the 192-channel concat
        // volume, the 96-channel first stem output or the 48-channel second is ever built.
        let d = self.disparities;
        let stem0 = ConcatVolumeConv::new(
            &match_left,
            &match_right,
            self.cc_stem0.weight(),
            self.cc_stem0.bias(),
            d,
        )?;
        let (_, _, h, w) = match_left.dims4("cc_stem")?;
        let mut cc = Tensor::zeros(&[1, self.cc_stem2.out_channels(), d, h, w]);
        let mut stem2 = self.cc_stem2.stream();
        let mut put = |(di, mut y): (usize, Tensor)| -> Result<()> {
            Act::Leaky.apply_(&mut y);
            Ok(put_depth_slice(&mut cc, di, &y)?)
        };
        self.cc_stem1.forward_slices(
            d,
            |di| {
                let mut s = stem0.slice(di)?;
                Act::Leaky.apply_(&mut s);
                Ok(s)
            },
            |_, mut y| {
                Act::Leaky.apply_(&mut y);
                match stem2.push(&y)? {
                    Some(out) => put(out),
                    None => Ok(()),
                }
            },
        )?;
        if let Some(out) = stem2.finish()? {
            put(out)?;
        }
        drop(stem0);
        trace.put("eav.cc_stem", &cc);
        let fv = self
            .feat_stem1
            .forward(&self.feat_stem0.forward(&ctx[0])?)?;
        trace.put("eav.feat_stem", &fv);
        let fv = fv.unsqueeze(2)?;
        let cfc = self.fuse_stem.forward(&ops::mul(&fv, &cc)?)?;
        trace.put("eav.fuse_stem", &cfc);
        trace.lap("cost volume stems");
        let (volume, prob) = self.eav_agg.forward(&cfc, &ctx, trace)?;
        trace.put("eav.agg.out.0", &volume);
        trace.put("eav.agg.out.1", &prob);
        let init_disp = disparity_regression(&prob)?;
        trace.put("eav.out.0", &match_left);
        trace.put("eav.out.1", &match_right);
        trace.put("eav.out.2", &volume);
        trace.put("eav.out.3", &init_disp);
        Ok(LookupVolumes {
            match_left,
            match_right,
            volume,
            init_disp,
        })
    }
}

/// `FeatureAtt(cv_chan, feat_chan)`: excites a cost volume with image features,
/// `cv * sigmoid(feat_att(feat))` broadcast over disparity; `feat_att` = BasicConv 1x1
/// (BatchNorm, LeakyReLU) to feat_chan / 2, then a 1x1 conv with bias to cv_chan.
pub struct FeatureAtt {
    proj: BasicConv,
    out: Conv2d,
}

impl FeatureAtt {
    pub fn load(vb: &WeightPath<'_>, cv_chan: usize, feat_chan: usize) -> Result<Self> {
        let f = vb.pp("feat_att");
        Ok(Self {
            proj: BasicConv::bn2d(&f.pp(0), feat_chan, feat_chan / 2, 1, 1, 0)?,
            out: Conv2d::square(&f.pp(1), feat_chan / 2, cv_chan, 1, 1, 0, true)?,
        })
    }

    /// # Shapes
    /// cv `[N, C, D, H, W]`, feat `[N, F, H, W]` -> `[N, C, D, H, W]` (in place)
    pub fn forward(&self, mut cv: Tensor, feat: &Tensor) -> Result<Tensor> {
        use rayon::prelude::*;
        let (n, c, d, h, w) = cv.dims5("FeatureAtt")?;
        let att = self
            .out
            .forward_act(&self.proj.forward(feat)?, Act::Sigmoid)?;
        att.expect_shape("FeatureAtt", &[n, c, h, w])?;
        let hw = h * w;
        if hw == 0 {
            return Ok(cv);
        }
        // One (n, c, d) slice per work item, each element one product: any thread count
        // gives the same bits.
        cv.data_mut()
            .par_chunks_mut(hw)
            .enumerate()
            .for_each(|(i, s)| {
                let a = &att.data()[(i / d) * hw..][..hw];
                s.iter_mut().zip(a).for_each(|(v, &g)| *v *= g);
            });
        Ok(cv)
    }
}

/// The excitation module names of IGEV's hourglass stages (`cost_agg.*`).
const FEATURE_ATT: [&str; 5] = [
    "feature_att_8",
    "feature_att_16",
    "feature_att_32",
    "feature_att_up_16",
    "feature_att_up_8",
];

/// IGEV-Stereo's geometry encoding volume, the modules `conv`, `desc`, `corr_stem`,
/// `corr_feature_att`, `cost_agg`, `classifier` of the model root (shared by IGEV-Stereo
/// and Selective-IGEV): match features `desc(conv(f))`, the group-wise correlation volume
/// (8 groups, max_disp / 4 disparities), corr_stem, FeatureAtt with the 1/4 features, the
/// hourglass with FeatureAtt at every stage, and the initial disparity as the expectation
/// of a plain softmax over disparity of the classifier.
pub struct GeometryEncodingVolume {
    conv: BasicConv,
    desc: Conv2d,
    corr_stem: BasicConv,
    corr_feature_att: FeatureAtt,
    cost_agg: Hourglass3d,
    /// feature_att_8, _16, _32, _up_16, _up_8 of `cost_agg`.
    cost_agg_att: Vec<FeatureAtt>,
    classifier: Conv3d,
    disparities: usize,
}

/// Volume channels (the group count of the correlation) and match feature channels.
const GWC_GROUPS: usize = 8;
const MATCH_CHANNELS: usize = 96;

impl CostVolume for GeometryEncodingVolume {
    const STAGE: &'static str = "geometry volume";

    fn load(root: &WeightPath<'_>, max_disp: usize) -> Result<Self> {
        let (g, c) = (GWC_GROUPS, MATCH_CHANNELS);
        let agg = root.pp("cost_agg");
        // FeatureAtt (cv channels, feature channels) of each stage: 1/8, 1/16, 1/32, 1/16, 1/8.
        let stage = [
            (2 * g, 64),
            (4 * g, 192),
            (6 * g, 160),
            (4 * g, 192),
            (2 * g, 64),
        ];
        Ok(Self {
            conv: BasicConv::in2d(&root.pp("conv"), c, c, 3, 1, 1)?,
            desc: Conv2d::square(&root.pp("desc"), c, c, 1, 1, 0, true)?,
            corr_stem: BasicConv::bn3d(&root.pp("corr_stem"), g, g, ConvSpec::cube(3, 1, 1))?,
            corr_feature_att: FeatureAtt::load(&root.pp("corr_feature_att"), g, c)?,
            cost_agg: Hourglass3d::load(&agg, g)?,
            cost_agg_att: FEATURE_ATT
                .iter()
                .zip(stage)
                .map(|(n, (cv, f))| FeatureAtt::load(&agg.pp(*n), cv, f))
                .collect::<Result<_>>()?,
            classifier: Conv3d::load(
                &root.pp("classifier"),
                g,
                1,
                (3, 3, 3),
                (1, 1, 1),
                (1, 1, 1),
                false,
            )?,
            disparities: max_disp / 4,
        })
    }

    /// # Shapes
    /// feat0_pair: the left/right 1/4 features on the batch axis `[2, 96, H/4, W/4]`;
    /// `left_feats` the left features at 1/4 .. 1/32.
    fn forward(
        &self,
        feat0_pair: &Tensor,
        left_feats: &[Tensor],
        trace: &mut Trace,
    ) -> Result<LookupVolumes> {
        let m = self.desc.forward(&self.conv.forward(feat0_pair)?)?;
        let (match_left, match_right) = split_pair(&m, "the geometry volume")?;
        drop(m);
        trace.put("desc.left", &match_left);
        trace.put("desc.right", &match_right);
        let gwc = great_volume::build_gwc_volume(
            &match_left,
            &match_right,
            self.disparities,
            GWC_GROUPS,
        )?;
        trace.put("gwc_volume", &gwc);
        let gwc = self.corr_stem.forward(&gwc)?;
        let gwc = self.corr_feature_att.forward(gwc, &left_feats[0])?;
        trace.put("corr_feature_att", &gwc);
        let volume = self.cost_agg.forward(
            &gwc,
            |i, y| self.cost_agg_att[i].forward(y, &left_feats[HOURGLASS_STAGE_LEVELS[i]]),
            trace,
            "cost_agg",
            &FEATURE_ATT,
        )?;
        drop(gwc);
        trace.put("cost_agg", &volume);
        let logits = self.classifier.forward(&volume)?.squeeze(1)?;
        let prob = ops::softmax(&logits, 1)?;
        trace.put("prob", &prob);
        let init_disp = disparity_regression(&prob)?;
        Ok(LookupVolumes {
            match_left,
            match_right,
            volume,
            init_disp,
        })
    }
}
