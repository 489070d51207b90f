//! GREAT-IGEV (`GREATStereo` of great_igev_stereo.py) in test mode.

use crate::attention::TransformerBlock;
use crate::encoder::MultiBasicEncoder;
use crate::layers::{
    Act, BasicConv, Conv2d, Conv2x, Conv3d, ConvKind, ConvSpec, ConvTranspose, DepthSlicedConv3d,
    Norm,
};
use crate::mobilenet::Mobilenetv2Encoder;
use crate::padder::InputPadder;
use crate::refiners::{
    AdaptiveGlobalRefiner, ExcitiveAttentionHourglassEncoder, GlobalAttentionFeatureRefiner,
};
use crate::trace::Trace;
use crate::update::BasicMultiUpdateBlock;
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use great_volume::{put_depth_slice, CombinedVolumeSampler, ConcatVolumeConv};
use great_weights::{WeightPath, Weights};

/// Smallest image side accepted. Inputs are padded to a multiple of 32 (the 1/32 level of
/// the feature pyramid must exist); below 16 pixels more than half of the padded image
/// would be replicated border, and the result would say little about the input.
pub const MIN_INPUT_SIDE: usize = 16;

/// Hyper-parameters of the official evaluator (great_igev_evaluator.sh).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IgevConfig {
    /// Maximum disparity at full resolution; the volume has max_disp / 4 levels.
    pub max_disp: usize,
    pub cv_radius: usize,
    pub cv_levels: usize,
    /// hidden = context channels at every GRU level.
    pub channels: usize,
}

impl Default for IgevConfig {
    fn default() -> Self {
        Self {
            max_disp: 192,
            cv_radius: 4,
            cv_levels: 2,
            channels: 128,
        }
    }
}

/// Keys of an official GREAT-IGEV checkpoint that the test-mode graph does not read:
/// training-only upsampling heads, the BatchNorm of `conv1_up` (a BasicConv with
/// bn=False), the `norm3` aliases of `downsample.1`, and BatchNorm step counters.
pub fn igev_optional_key(key: &str) -> bool {
    key.starts_with("spx.")
        || key.starts_with("spx_2.")
        || key.starts_with("spx_4.")
        || key.contains("conv1_up.bn.")
        || key.contains(".norm3.")
        || key.ends_with("num_batches_tracked")
}

/// The excitive attention volume (`ExcitiveAttentionVolume(96, max_disp, 8)`).
struct ExcitiveAttentionVolume {
    global_spatial_refiner: AdaptiveGlobalRefiner,
    refinements: Vec<TransformerBlock>,
    global_context_refiner: GlobalAttentionFeatureRefiner,
    cc_stem0: Conv3d,
    /// 3x3x3 96 -> 48 (BatchNorm folded, LeakyReLU applied by the caller), by depth slices.
    cc_stem1: DepthSlicedConv3d,
    cc_stem1_channels: usize,
    cc_stem2: BasicConv,
    feat_stem0: BasicConv,
    feat_stem1: Conv2d,
    fuse_stem: BasicConv,
    eav_agg: ExcitiveAttentionHourglassEncoder,
    disparities: usize,
}

struct EavOut {
    match_left: Tensor,
    match_right: Tensor,
    volume: Tensor,
    init_disp: Tensor,
}

impl ExcitiveAttentionVolume {
    fn load(vb: &WeightPath<'_>, c: usize, max_disp: usize, groups: usize) -> Result<Self> {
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
            global_context_refiner: GlobalAttentionFeatureRefiner::load(
                &vb.pp("global_context_refiner"),
                groups,
            )?,
            cc_stem0,
            cc_stem1: DepthSlicedConv3d::from_conv3d(
                &Conv3d::load(
                    &cc.pp(1).pp("conv"),
                    c,
                    c / 2,
                    (3, 3, 3),
                    (1, 1, 1),
                    (1, 1, 1),
                    false,
                )?
                .fold_bn(&cc.pp(1).pp("bn"))?,
            )?,
            cc_stem1_channels: c / 2,
            cc_stem2: BasicConv::bn3d(&cc.pp(2), c / 2, groups, ConvSpec::cube(3, 1, 1))?,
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

    /// # Shapes
    /// feats: left/right pairs on the batch axis `[2, ...]` at 1/4 .. 1/32; `left_feats`
    /// the left halves.
    fn forward(
        &self,
        feat0_pair: &Tensor,
        left_feats: &[Tensor],
        trace: &mut Trace,
    ) -> Result<EavOut> {
        let mut m = self.global_spatial_refiner.forward(feat0_pair)?;
        put_pair(trace, "eav.global_spatial_refiner", &m)?;
        let (_, c, h, w) = m.dims4("ExcitiveAttentionVolume")?;
        let pos = ops::sine_position_embedding(c, h, w)?;
        trace.put("eav.matching_pos", &pos);
        ops::add_(&mut m, &pos)?;
        for (i, blk) in self.refinements.iter().enumerate() {
            m = blk.forward(&m)?;
            put_pair(
                trace,
                &format!("eav.global_matching_refiner.refinement_{}", i + 1),
                &m,
            )?;
        }
        let mut halves = ops::split(&m, &[1, 1], 0)?;
        let match_right = halves.pop().expect("two halves");
        let match_left = halves.pop().expect("two halves");

        trace.lap("matching attention");
        let ctx = self.global_context_refiner.forward(left_feats, trace)?;
        trace.lap("context attention");
        for (i, t) in ctx.iter().enumerate() {
            trace.put(format!("eav.context_left.{i}"), t);
        }

        // cc_stem.0 (factorised, one disparity slice at a time) feeds cc_stem.1 slice by
        // slice: neither the 192-channel concat volume nor the 96-channel first stem
        // output is ever built.
        let d = self.disparities;
        let stem0 = ConcatVolumeConv::new(
            &match_left,
            &match_right,
            self.cc_stem0.weight(),
            self.cc_stem0.bias(),
            d,
        )?;
        let (_, _, h, w) = match_left.dims4("cc_stem")?;
        let mut cc1 = Tensor::zeros(&[1, self.cc_stem1_channels, d, h, w]);
        self.cc_stem1.forward_slices(
            d,
            |di| {
                let mut s = stem0.slice(di)?;
                Act::Leaky.apply_(&mut s);
                Ok(s)
            },
            |di, mut y| {
                Act::Leaky.apply_(&mut y);
                Ok(put_depth_slice(&mut cc1, di, &y)?)
            },
        )?;
        drop(stem0);
        let cc = self.cc_stem2.forward(&cc1)?;
        drop(cc1);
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
        Ok(EavOut {
            match_left,
            match_right,
            volume,
            init_disp,
        })
    }
}

fn put_pair(trace: &mut Trace, name: &str, pair: &Tensor) -> Result<()> {
    if trace.enabled() {
        let halves = ops::split(pair, &[1, 1], 0)?;
        trace.put(format!("{name}.left"), &halves[0]);
        trace.put(format!("{name}.right"), &halves[1]);
        trace.put(format!("{name}.0"), &halves[0]);
        trace.put(format!("{name}.1"), &halves[1]);
    }
    Ok(())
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

/// `context_upsample`: each full-resolution pixel is a convex combination (weights `[N,
/// 9, 4h, 4w]`) of the 3x3 neighbourhood of its 1/4-resolution parent.
pub fn context_upsample(disp_low: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let (n, _, h, w) = disp_low.dims4("context_upsample")?;
    let unf = ops::unfold(disp_low, 3, 1, 1)?.reshape(&[n, 9, h, w])?;
    let up = ops::interpolate_nearest(&unf, 4 * h, 4 * w)?;
    let prod = ops::mul(&up, weights)?;
    Ok(ops::sum_axis(&prod, 1)?)
}

/// Output of one GREAT-IGEV forward.
pub struct IgevOutput {
    /// Disparity at the input resolution `[1, 1, H, W]` (padding cropped).
    pub disparity: Tensor,
    /// Initial disparity of the excitive attention volume, 1/4 of the padded size.
    pub init_disp: Tensor,
}

/// GREAT-IGEV with its weights loaded (BatchNorm folded).
pub struct GreatIgev {
    cfg: IgevConfig,
    feature: Mobilenetv2Encoder,
    stem_2: (BasicConv, Conv2d),
    stem_4: (BasicConv, Conv2d),
    excitive_attention_volume: ExcitiveAttentionVolume,
    cnet: MultiBasicEncoder,
    context_zqr_convs: Vec<Conv2d>,
    update_block: BasicMultiUpdateBlock,
    spx_2_gru: Conv2x,
    spx_gru: ConvTranspose,
}

impl GreatIgev {
    /// Builds the network from `weights` (keys without `module.`).
    pub fn load(weights: &Weights, cfg: IgevConfig) -> Result<Self> {
        if cfg.max_disp == 0 || !cfg.max_disp.is_multiple_of(32) {
            return Err(ModelError::Input(format!(
                "max disparity must be a positive multiple of 32 (the volume is halved three times at 1/4 resolution), got {}",
                cfg.max_disp
            )));
        }
        let vb = weights.pp("");
        let c = cfg.channels;
        let stem = |name: &str, cin: usize, cout: usize| -> Result<(BasicConv, Conv2d)> {
            let p = vb.pp(name);
            Ok((
                BasicConv::in2d(&p.pp(0), cin, cout, 3, 2, 1)?,
                Conv2d::square(&p.pp(1), cout, cout, 3, 1, 1, false)?,
            ))
        };
        let cv_channels = cfg.cv_levels * (2 * cfg.cv_radius + 1) * (8 + 1);
        Ok(Self {
            cfg,
            feature: Mobilenetv2Encoder::load(&vb.pp("feature"))?,
            stem_2: stem("stem_2", 3, 32)?,
            stem_4: stem("stem_4", 32, 48)?,
            excitive_attention_volume: ExcitiveAttentionVolume::load(
                &vb.pp("excitive_attention_volume"),
                96,
                cfg.max_disp,
                8,
            )?,
            cnet: MultiBasicEncoder::load(&vb.pp("cnet"), 2, c)?,
            context_zqr_convs: (0..3)
                .map(|i| Conv2d::square(&vb.pp("context_zqr_convs").pp(i), c, 3 * c, 3, 1, 1, true))
                .collect::<Result<_>>()?,
            update_block: BasicMultiUpdateBlock::load(&vb.pp("update_block"), c, cv_channels)?,
            spx_2_gru: Conv2x::load(&vb.pp("spx_2_gru"), 32, 32, Norm::Batch)?,
            spx_gru: ConvTranspose::load(&vb.pp("spx_gru").pp(0), 64, 9, false, true)?,
        })
    }

    pub fn config(&self) -> IgevConfig {
        self.cfg
    }

    fn stem(s: &(BasicConv, Conv2d), x: &Tensor) -> Result<Tensor> {
        let mut y = s.1.forward(&s.0.forward(x)?)?;
        ops::instance_norm_(&mut y, crate::layers::IN_EPS)?;
        ops::relu_(&mut y);
        Ok(y)
    }

    /// Full inference on one pair of images `[1, 3, H, W]` with values 0..255: pads to a
    /// multiple of 32 (replicate, centred), runs `iters` GRU iterations and crops back.
    pub fn infer(
        &self,
        left: &Tensor,
        right: &Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<IgevOutput> {
        let (n, c, h, w) = left.dims4("GreatIgev::infer")?;
        if left.shape() != right.shape() {
            return Err(ModelError::Input(format!(
                "left is {}x{} but right is {}x{}: a stereo pair must have equal sizes",
                w,
                h,
                right.shape().get(3).copied().unwrap_or(0),
                right.shape().get(2).copied().unwrap_or(0)
            )));
        }
        if n != 1 || c != 3 {
            return Err(ModelError::Input(format!(
                "expected one RGB image [1, 3, H, W], got {:?}",
                left.shape()
            )));
        }
        if iters == 0 {
            return Err(ModelError::Input("iterations must be at least 1".into()));
        }
        let padder = InputPadder::new(h, w, 32);
        if h < MIN_INPUT_SIDE || w < MIN_INPUT_SIDE {
            return Err(ModelError::Input(format!(
                "images of {w}x{h} are too small: at least {MIN_INPUT_SIDE}x{MIN_INPUT_SIDE} pixels are needed"
            )));
        }
        let l = padder.pad(left)?;
        let r = padder.pad(right)?;
        let (disp_up, init_disp) = self.forward_padded(&l, &r, iters, trace)?;
        Ok(IgevOutput {
            disparity: padder.unpad(&disp_up)?,
            init_disp,
        })
    }

    /// The network on already padded inputs (H, W multiples of 32): returns the upsampled
    /// final disparity and the initial 1/4-resolution disparity.
    pub fn forward_padded(
        &self,
        left: &Tensor,
        right: &Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<(Tensor, Tensor)> {
        if iters == 0 {
            return Err(ModelError::Input("iterations must be at least 1".into()));
        }
        let norm = |x: &Tensor| x.map(|v| 2.0 * (v / 255.0) - 1.0);
        let pair = ops::cat(&[&norm(left), &norm(right)], 0)?;

        let feats = self.feature.forward(&pair, trace)?;
        let stem_2x = Self::stem(&self.stem_2, &pair)?;
        let stem_4x = Self::stem(&self.stem_4, &stem_2x)?;
        put_pair(trace, "stem_2x", &stem_2x)?;
        put_pair(trace, "stem_4x", &stem_4x)?;
        let mut left_feats = Vec::with_capacity(4);
        for (i, f) in feats.iter().enumerate() {
            put_pair(trace, &format!("feature.{i}"), f)?;
            let halves = ops::split(f, &[1, 1], 0)?;
            trace.put(format!("feature.left.{i}"), &halves[0]);
            trace.put(format!("feature.right.{i}"), &halves[1]);
            left_feats.push(halves.into_iter().next().expect("left half"));
        }
        let feat0_pair = ops::cat(&[&feats[0], &stem_4x], 1)?;
        left_feats[0] = ops::narrow(&feat0_pair, 0, 0, 1)?;
        let stem_2x_left = ops::narrow(&stem_2x, 0, 0, 1)?;
        drop(feats);
        trace.lap("features");

        let eav = self
            .excitive_attention_volume
            .forward(&feat0_pair, &left_feats, trace)?;
        drop(left_feats);
        trace.lap("excitive hourglass");

        let x = norm(left);
        let cnet = self.cnet.forward(&x)?;
        let mut net: Vec<Tensor> = Vec::with_capacity(3);
        let mut inp: Vec<Vec<Tensor>> = Vec::with_capacity(3);
        for (i, (level, conv)) in cnet.iter().zip(&self.context_zqr_convs).enumerate() {
            trace.put(format!("cnet.{i}.0"), &level[0]);
            trace.put(format!("cnet.{i}.1"), &level[1]);
            net.push(ops::tanh(&level[0]));
            let z = conv.forward(&ops::relu(&level[1]))?;
            trace.put(format!("context_zqr_convs.{i}"), &z);
            inp.push(ops::chunk(&z, 3, 1)?);
        }
        let mut net: [Tensor; 3] = net
            .try_into()
            .map_err(|_| ModelError::Input("context levels".into()))?;
        trace.lap("context network");

        let sampler = CombinedVolumeSampler::new(
            &eav.match_left,
            &eav.match_right,
            &eav.volume,
            self.cfg.cv_radius,
            self.cfg.cv_levels,
        )?;
        if trace.enabled() {
            let (g, l) = sampler.pyramids();
            for (i, t) in g.iter().enumerate() {
                trace.put(format!("cv.global_volume_pyramid.{i}"), t);
            }
            for (i, t) in l.iter().enumerate() {
                trace.put(format!("cv.local_volume_pyramid.{i}"), t);
            }
        }
        drop(eav.volume);
        let mut disp = eav.init_disp.clone();
        for it in 0..iters {
            let name = format!("gru_iter{it}");
            let first = it == 0;
            let geo = sampler.lookup(&disp)?;
            if first && trace.enabled() {
                let (b, _, h, w) = disp.dims4("coords")?;
                trace.put(
                    format!("{name}.coords"),
                    &Tensor::from_fn(&[b, h, w, 1], |i| (i % w) as f32),
                );
                trace.put(format!("{name}.disp_in"), &disp);
                trace.put(format!("{name}.geo_feat"), &geo);
            }
            let mut sub = Trace::off();
            let t = if first { &mut *trace } else { &mut sub };
            let upd = self
                .update_block
                .forward(&mut net, &inp, &geo, &disp, t, &name)?;
            ops::add_(&mut disp, &upd)?;
            if first {
                for (i, n) in net.iter().enumerate() {
                    trace.put(format!("{name}.update_block.0.{i}"), n);
                }
                trace.put_with(format!("{name}.update_block.1"), || {
                    self.update_block.mask_features(&net[0]).ok()
                });
                trace.put(format!("{name}.update_block.2"), &upd);
                trace.put(format!("{name}.disp_out_lowres"), &disp);
            }
        }
        let mask_feat = self.update_block.mask_features(&net[0])?;
        trace.lap("GRU iterations");
        let up = self.upsample_disp(&disp, &mask_feat, &stem_2x_left)?;
        trace.lap("upsampling");
        if iters == 1 {
            trace.put("gru_iter0.disp_up", &up);
        }
        Ok((up, eav.init_disp))
    }

    fn upsample_disp(
        &self,
        disp: &Tensor,
        mask_feat_4: &Tensor,
        stem_2x: &Tensor,
    ) -> Result<Tensor> {
        let xspx = self.spx_2_gru.forward(mask_feat_4, stem_2x)?;
        let spx = ops::softmax(&self.spx_gru.forward(&xspx)?, 1)?;
        let d4 = ops::mul_scalar(disp, 4.0);
        context_upsample(&d4, &spx)
    }
}
