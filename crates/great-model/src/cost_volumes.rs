//! The matching stage every GREAT network runs on its 1/4 features (Spatial Attention by
//! `AdaptiveGlobalRefiner`, Matching Attention by the `TransformerFeatureRefiner`), and the
//! excitive attention volume of GREAT-IGEV and GREAT-Selective (`ExcitiveAttentionVolume`
//! of cost_volumes.py: concat volume, Volume Attention hourglass, initial disparity), and
//! the geometry encoding volume of IGEV-Stereo and Selective-IGEV (their igev_stereo.py:
//! group-wise correlation, FeatureAtt hourglass, initial disparity).

use crate::attention::TransformerBlock;
use crate::bands::{BandRows, Banding, RowConv};
use crate::features::{split_pair, CostVolume};
use crate::layers::{Act, BasicConv, Conv2d, Conv3d, ConvKind, ConvSpec, DepthSlicedConv3d, Norm};
use crate::refiners::{
    AdaptiveGlobalRefiner, ExcitiveAttentionHourglassEncoder, GlobalAttentionFeatureRefiner,
    Hourglass3d, HourglassNames, HOURGLASS_STAGE_LEVELS,
};
use crate::slabs;
use crate::trace::Trace;
use crate::Result;
use great_tensor::{ops, Tensor};
use great_volume::{put_depth_slice, ConcatVolumeConv};
use great_weights::WeightPath;
use std::ops::Range;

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
    ///
    /// `pair` is dropped once the spatial refiner has read it (the refinements then hold
    /// one pair of maps less: 288 MB at Middlebury-F).
    pub fn forward(&self, pair: Tensor, trace: &mut Trace, name: &str) -> Result<(Tensor, Tensor)> {
        let mut m = self.global_spatial_refiner.forward(&pair)?;
        drop(pair);
        let n = |s: &str| {
            if name.is_empty() {
                s.to_string()
            } else {
                format!("{name}.{s}")
            }
        };
        trace.put_pair(&n("global_spatial_refiner"), &m)?;
        trace.lap("spatial refiner");
        let (_, c, h, w) = m.dims4("MatchingAttention")?;
        let pos = ops::sine_position_embedding(c, h, w)?;
        trace.put(n("matching_pos"), &pos);
        trace.put(n("matching_pos.left"), &pos);
        trace.put(n("matching_pos.right"), &pos);
        ops::add_(&mut m, &pos)?;
        let bands = match trace.plan().cost_volume {
            Banding::Rows(rows) if !trace.enabled() => Some(rows),
            _ => None,
        };
        for (i, blk) in self.refinements.iter().enumerate() {
            m = match bands {
                Some(rows) => banded_block(blk, &m, rows)?,
                None => blk.forward(&m)?,
            };
            trace.put_pair(
                &n(&format!("global_matching_refiner.refinement_{}", i + 1)),
                &m,
            )?;
        }
        split_pair(&m, "matching attention")
    }
}

/// `blk` on a pair in bands of `rows` rows, each with the halo its feed-forward's
/// depthwise convolutions read (the cross attention reads each row alone): the block's
/// feed-forward holds five 192-channel maps of the pair, 2.9 GB at 1/4 of Middlebury's
/// full size, where a band of 64 rows holds a tenth of that. The same bits
/// (tests/memory_plan.rs).
///
/// # Shapes
/// pair `[2, C, H, W]` -> `[2, C, H, W]`
fn banded_block(blk: &TransformerBlock, pair: &Tensor, rows: usize) -> Result<Tensor> {
    let h = pair.dim(2)?;
    let mut out = None;
    for target in slabs::chunks(h, rows) {
        let band = slabs::input_band(target.clone(), h, (1, 1), 1, |b| blk.band(b))?;
        let y = blk.forward(&*slabs::take_rows(pair, band.row0..band.row0 + band.h)?)?;
        slabs::put_rows_into(&mut out, h, &y, band.row0, target)?;
    }
    slabs::filled(out)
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
        feat0_pair: Tensor,
        left_feats: &[Tensor],
        trace: &mut Trace,
    ) -> Result<LookupVolumes> {
        let (match_left, match_right) = self.matching.forward(feat0_pair, trace, "eav")?;
        trace.lap("matching attention");
        let ctx = self.global_context_refiner.forward(left_feats, trace)?;
        // The outlook attention's window buffers, kept for reuse as it freed them, would
        // stay resident through the volume stages (230 MiB at 384x1248) where nothing of
        // their size is made.
        great_tensor::release_spare_buffers();
        trace.lap("context attention");
        for (i, t) in ctx.iter().enumerate() {
            trace.put(format!("eav.context_left.{i}"), t);
        }

        let fv = self
            .feat_stem1
            .forward(&self.feat_stem0.forward(&ctx[0])?)?;
        trace.put("eav.feat_stem", &fv);
        let (volume, init_disp) = match trace.plan().cost_volume {
            Banding::Rows(rows) if !trace.enabled() => {
                self.forward_slabs(&match_left, &match_right, &fv, &ctx, rows, trace)?
            }
            _ => {
                let mut cc = self.cc_volume(&match_left)?;
                self.stems(&match_left, &match_right, |di, y| {
                    Ok(put_depth_slice(&mut cc, di, &y)?)
                })?;
                trace.put("eav.cc_stem", &cc);
                let cfc = self.fuse(cc, &fv)?;
                trace.put("eav.fuse_stem", &cfc);
                trace.lap("cost volume stems");
                let (volume, prob) = self.eav_agg.forward(cfc, &ctx, trace)?;
                trace.put("eav.agg.out.0", &volume);
                trace.put("eav.agg.out.1", &prob);
                (volume, disparity_regression(&prob)?)
            }
        };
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

impl ExcitiveAttentionVolume {
    /// cc_stem on the match features (whole maps or a slab of their rows): `put(di, y)` is
    /// given each disparity slice `[1, 8, h, W]` of its output in order.
    ///
    /// cc_stem.0 (factorised, one disparity slice at a time) feeds cc_stem.1 slice by
    /// slice, and cc_stem.1 feeds cc_stem.2 the same way: none of the 192-channel concat
    /// volume, the 96-channel first stem output or the 48-channel second is ever built.
    ///
    /// # Shapes
    /// match features `[1, 96, h, W]` each
    fn stems(
        &self,
        match_left: &Tensor,
        match_right: &Tensor,
        mut put: impl FnMut(usize, Tensor) -> Result<()>,
    ) -> Result<()> {
        let d = self.disparities;
        let stem0 = ConcatVolumeConv::new(
            match_left,
            match_right,
            self.cc_stem0.weight(),
            self.cc_stem0.bias(),
            d,
        )?;
        let mut stem2 = self.cc_stem2.stream();
        let mut put = |(di, mut y): (usize, Tensor)| -> Result<()> {
            Act::Leaky.apply_(&mut y);
            put(di, y)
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
        Ok(())
    }

    /// The empty cc volume for match features `[1, C, H, W]`.
    fn cc_volume(&self, match_left: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = match_left.dims4("cc_stem")?;
        let c = self.cc_stem2.out_channels();
        Ok(Tensor::zeros(&[1, c, self.disparities, h, w]))
    }

    /// The rows [`ExcitiveAttentionVolume::stems`] makes of a slab of the match features'
    /// rows. cc_stem.0's 2-D convolutions (a (kh, kw) one of the left features, kh x 1 ones
    /// of the right) are counted as one Winograd F(4x4) layer: whole 4-row tiles, which
    /// loses at least the rows that F(2x2) or a direct convolution loses.
    fn stems_band(&self, b: BandRows) -> Option<BandRows> {
        let kh = self.cc_stem0.weight().shape()[3];
        let b = b.conv(RowConv {
            k: kh,
            s: 1,
            p: kh / 2,
            tile: Some(4),
            window: false,
        })?;
        self.cc_stem2.band(self.cc_stem1.band(b)?)
    }

    /// fuse_stem of cc * feat_stem (broadcast over disparity), cc dropped once read.
    fn fuse(&self, mut cc: Tensor, fv: &Tensor) -> Result<Tensor> {
        excite_by_depth_(&mut cc, fv)?;
        self.fuse_stem.forward(&cc)
    }

    /// The stems and the aggregation's first stage in slabs of `rows` rows of the 1/4
    /// volume ([`crate::slabs`]): cc in slabs of the match features (halo: the stems'
    /// rows), fuse_stem, conv0, feature_attn_4 and the hourglass's conv1 in slabs of cc
    /// (halo: their rows; slabs of fewer rows for more disparities, as they are held
    /// beside cc and conv1), then the rest of the hourglass on whole maps
    /// ([`ExcitiveAttentionHourglassEncoder::forward_from_conv1`]). The most held is 1.25
    /// volumes (cc and conv1, then the output and agg_1) where whole maps held three and
    /// more.
    fn forward_slabs(
        &self,
        match_left: &Tensor,
        match_right: &Tensor,
        fv: &Tensor,
        ctx: &[Tensor],
        rows: usize,
        trace: &mut Trace,
    ) -> Result<(Tensor, Tensor)> {
        let h = match_left.dims4("excitive attention volume")?.2;
        // The stems' slabs hold 2-D maps and a few disparity slices at a time (their rows
        // go straight into cc), about 3.3 MB a row at Middlebury-F's 744 columns and 48
        // levels: twice the rows up to 48 levels (4 slabs at Middlebury-F instead of 8:
        // 1373 -> 1230 GMAC for GREAT-IGEV, the stems being the stage's costliest layers;
        // 4 times the rows took GREAT-IGEV's peak over 3 GiB), as many as asked above.
        let mut cc = self.cc_volume(match_left)?;
        let stem_rows = slabs::slab_rows(2 * rows, self.disparities).max(rows);
        for target in slabs::chunks(h, slabs::slab_rows(stem_rows, 0)) {
            let band = slabs::input_band(target.clone(), h, (1, 1), 4, |b| self.stems_band(b))?;
            let r = band.row0..band.row0 + band.h;
            self.stems(
                &*slabs::take_rows(match_left, r.clone())?,
                &*slabs::take_rows(match_right, r.clone())?,
                |di, y| {
                    Ok(great_volume::put_depth_slice_rows(
                        &mut cc,
                        di,
                        &y,
                        r.start,
                        target.clone(),
                    )?)
                },
            )?;
        }
        trace.lap("cost volume stems");
        let rows = slabs::slab_rows(rows, self.disparities);
        let mut conv1 = None;
        for target in slabs::chunks(h / 2, rows / 2) {
            let band = slabs::input_band(target.clone(), h, (2, 1), 4, |b| {
                self.eav_agg.to_conv1_band(self.fuse_stem.band(b)?)
            })?;
            let r = band.row0..band.row0 + band.h;
            let x = self.fuse(
                slabs::take_rows(&cc, r.clone())?.into_owned(),
                &*slabs::take_rows(fv, r.clone())?,
            )?;
            let y = self.eav_agg.to_conv1(x, ctx, r.clone())?;
            slabs::put_rows_into(&mut conv1, h / 2, &y, r.start / 2, target)?;
        }
        drop(cc);
        let (volume, prob) = self
            .eav_agg
            .forward_from_conv1(slabs::filled(conv1)?, ctx, trace)?;
        Ok((volume, disparity_regression(&prob)?))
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

    /// The gate `sigmoid(feat_att(feat))`.
    ///
    /// # Shapes
    /// feat `[N, F, H, W]` -> `[N, C, H, W]`
    pub fn gate(&self, feat: &Tensor) -> Result<Tensor> {
        self.out
            .forward_act(&self.proj.forward(feat)?, Act::Sigmoid)
    }

    /// # Shapes
    /// cv `[N, C, D, H, W]`, feat `[N, F, H, W]` -> `[N, C, D, H, W]` (in place)
    pub fn forward(&self, mut cv: Tensor, feat: &Tensor) -> Result<Tensor> {
        excite_by_depth_(&mut cv, &self.gate(feat)?)?;
        Ok(cv)
    }
}

/// cv *= att broadcast over disparity, in place (cv * att and att * cv are the same
/// bits: IEEE multiplication commutes).
///
/// # Shapes
/// cv `[N, C, D, H, W]`, att `[N, C, H, W]`
fn excite_by_depth_(cv: &mut Tensor, att: &Tensor) -> Result<()> {
    use rayon::prelude::*;
    let (n, c, d, h, w) = cv.dims5("excite_by_depth_")?;
    att.expect_shape("excite_by_depth_", &[n, c, h, w])?;
    let hw = h * w;
    if hw == 0 {
        return Ok(());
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
    Ok(())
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
        feat0_pair: Tensor,
        left_feats: &[Tensor],
        trace: &mut Trace,
    ) -> Result<LookupVolumes> {
        // One image at a time (every op is per sample: the same bits), so that the
        // pair's 96-channel maps are not held three times over.
        let one = |i: usize| -> Result<Tensor> {
            let f = ops::narrow(&feat0_pair, 0, i, 1)?;
            let x = self.conv.forward(&f)?;
            drop(f);
            self.desc.forward(&x)
        };
        let match_left = one(0)?;
        let match_right = one(1)?;
        drop(feat0_pair);
        trace.put("desc.left", &match_left);
        trace.put("desc.right", &match_right);
        let (volume, init_disp) = match trace.plan().cost_volume {
            Banding::Rows(rows) if !trace.enabled() => {
                self.forward_slabs(&match_left, &match_right, left_feats, rows, trace)?
            }
            _ => self.forward_whole(&match_left, &match_right, left_feats, trace)?,
        };
        Ok(LookupVolumes {
            match_left,
            match_right,
            volume,
            init_disp,
        })
    }
}

const COST_AGG: HourglassNames<'static> = HourglassNames {
    name: "cost_agg",
    stages: &FEATURE_ATT,
};

impl GeometryEncodingVolume {
    /// The volume and the initial disparity on whole maps.
    fn forward_whole(
        &self,
        match_left: &Tensor,
        match_right: &Tensor,
        left_feats: &[Tensor],
        trace: &mut Trace,
    ) -> Result<(Tensor, Tensor)> {
        let gwc =
            great_volume::build_gwc_volume(match_left, match_right, self.disparities, GWC_GROUPS)?;
        trace.put("gwc_volume", &gwc);
        let v = self.corr_stem.forward(&gwc)?;
        drop(gwc);
        let v = self.corr_feature_att.forward(v, &left_feats[0])?;
        trace.put("corr_feature_att", &v);
        let volume = self.cost_agg.forward(
            v,
            |i, y, _| self.cost_agg_att[i].forward(y, &left_feats[HOURGLASS_STAGE_LEVELS[i]]),
            trace,
            &COST_AGG,
        )?;
        trace.put("cost_agg", &volume);
        let init_disp = self.initial_disparity(&volume, trace)?;
        Ok((volume, init_disp))
    }

    /// [`GeometryEncodingVolume::forward_whole`] with its first part in slabs of `rows`
    /// rows of the 1/4 volume ([`crate::slabs`]): the correlation, corr_stem, its
    /// excitation and the hourglass's conv1 in slabs of the match features (halo:
    /// corr_stem's and conv1's rows), then the rest of the hourglass and the head on whole
    /// maps ([`Hourglass3d::forward_from_conv1`]). The excitations' gates are 2-D and
    /// computed once, on whole maps. The most held is 1.25 volumes (the output and agg_1)
    /// where whole maps held three; the slabs hold nothing else but conv1, so their rows
    /// need not shrink with more disparities.
    fn forward_slabs(
        &self,
        match_left: &Tensor,
        match_right: &Tensor,
        left_feats: &[Tensor],
        rows: usize,
        trace: &mut Trace,
    ) -> Result<(Tensor, Tensor)> {
        let d = self.disparities;
        let rows = slabs::slab_rows(rows, 0);
        let h = match_left.dims4("geometry volume")?.2;
        let gate0 = self.corr_feature_att.gate(&left_feats[0])?;
        let gates = (0..FEATURE_ATT.len())
            .map(|i| self.cost_agg_att[i].gate(&left_feats[HOURGLASS_STAGE_LEVELS[i]]))
            .collect::<Result<Vec<_>>>()?;
        let excite = |i: usize, mut y: Tensor, rows: Range<usize>| -> Result<Tensor> {
            excite_by_depth_(&mut y, &*slabs::take_rows(&gates[i], rows)?)?;
            Ok(y)
        };
        let mut conv1 = None;
        for target in slabs::chunks(h / 2, rows / 2) {
            let band = slabs::input_band(target.clone(), h, (2, 1), 4, |b| {
                self.cost_agg.down_band(self.corr_stem.band(b)?)
            })?;
            let r = band.row0..band.row0 + band.h;
            let gwc = great_volume::build_gwc_volume(
                &*slabs::take_rows(match_left, r.clone())?,
                &*slabs::take_rows(match_right, r.clone())?,
                d,
                GWC_GROUPS,
            )?;
            let mut v = self.corr_stem.forward(&gwc)?;
            drop(gwc);
            excite_by_depth_(&mut v, &*slabs::take_rows(&gate0, r.clone())?)?;
            let half = r.start / 2..r.end / 2;
            let y = excite(0, self.cost_agg.down(v)?, half.clone())?;
            slabs::put_rows_into(&mut conv1, h / 2, &y, half.start, target)?;
        }
        let volume =
            self.cost_agg
                .forward_from_conv1(slabs::filled(conv1)?, excite, trace, &COST_AGG)?;
        let init_disp = self.initial_disparity(&volume, trace)?;
        Ok((volume, init_disp))
    }

    /// The classifier, a plain softmax over disparity (in place) and the regression.
    ///
    /// # Shapes
    /// volume `[N, 8, D, H, W]` -> `[N, 1, H, W]`
    fn initial_disparity(&self, volume: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        let mut prob = self.classifier.forward(volume)?.squeeze(1)?;
        ops::softmax_with_(&mut prob, 1, None)?;
        trace.put("prob", &prob);
        disparity_regression(&prob)
    }
}
