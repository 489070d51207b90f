//! What GREAT-IGEV and GREAT-Selective compute before their GRU iterations, and the same
//! top-level module names in both (`feature`, `stem_2`, `stem_4`,
//! `excitive_attention_volume`): the MobileNetV2 feature pyramid with the image stems, then
//! the excitive attention volume on it.

use crate::cost_volumes::{EavOut, ExcitiveAttentionVolume};
use crate::layers::{BasicConv, Conv2d, IN_EPS};
use crate::mobilenet::Mobilenetv2Encoder;
use crate::trace::Trace;
use crate::Result;
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;

/// `stem_2` / `stem_4`: BasicConvIN (stride 2) -> conv 3x3 -> InstanceNorm -> ReLU.
struct Stem(BasicConv, Conv2d);

impl Stem {
    fn load(vb: &WeightPath<'_>, cin: usize, cout: usize) -> Result<Self> {
        Ok(Self(
            BasicConv::in2d(&vb.pp(0), cin, cout, 3, 2, 1)?,
            Conv2d::square(&vb.pp(1), cout, cout, 3, 1, 1, false)?,
        ))
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = self.1.forward(&self.0.forward(x)?)?;
        ops::instance_norm_(&mut y, IN_EPS)?;
        ops::relu_(&mut y);
        Ok(y)
    }
}

/// The excitive volume and what the update loop needs besides it.
pub struct ExcitiveOut {
    pub eav: EavOut,
    /// The left image's `stem_2x` `[1, 32, H/2, W/2]`, for the context upsampling.
    pub stem_2x_left: Tensor,
}

/// `feature` + `stem_2` + `stem_4` + `excitive_attention_volume(96, max_disp, 8)`.
pub struct ExcitiveFeatures {
    feature: Mobilenetv2Encoder,
    stem_2: Stem,
    stem_4: Stem,
    excitive_attention_volume: ExcitiveAttentionVolume,
}

impl ExcitiveFeatures {
    /// From the model root.
    pub fn load(root: &WeightPath<'_>, max_disp: usize) -> Result<Self> {
        Ok(Self {
            feature: Mobilenetv2Encoder::load(&root.pp("feature"))?,
            stem_2: Stem::load(&root.pp("stem_2"), 3, 32)?,
            stem_4: Stem::load(&root.pp("stem_4"), 32, 48)?,
            excitive_attention_volume: ExcitiveAttentionVolume::load(
                &root.pp("excitive_attention_volume"),
                96,
                max_disp,
                8,
            )?,
        })
    }

    /// Left and right run as one batch of two through the trunk and the stems (every op
    /// there is per sample).
    ///
    /// # Shapes
    /// pair: the normalised left and right images on the batch axis `[2, 3, H, W]`
    pub fn forward(&self, pair: &Tensor, trace: &mut Trace) -> Result<ExcitiveOut> {
        let feats = self.feature.forward(pair, trace)?;
        let stem_2x = self.stem_2.forward(pair)?;
        let stem_4x = self.stem_4.forward(&stem_2x)?;
        trace.put_pair("stem_2x", &stem_2x)?;
        trace.put_pair("stem_4x", &stem_4x)?;
        let mut left_feats = Vec::with_capacity(4);
        for (i, f) in feats.iter().enumerate() {
            trace.put_pair(&format!("feature.{i}"), f)?;
            let mut halves = ops::split(f, &[1, 1], 0)?.into_iter();
            let (Some(l), Some(r)) = (halves.next(), halves.next()) else {
                return Err(crate::ModelError::Input(
                    "feature pyramid needs a left/right pair".into(),
                ));
            };
            trace.put(format!("feature.left.{i}"), &l);
            trace.put(format!("feature.right.{i}"), &r);
            left_feats.push(l);
        }
        let feat0_pair = ops::cat(&[&feats[0], &stem_4x], 1)?;
        left_feats[0] = ops::narrow(&feat0_pair, 0, 0, 1)?;
        let stem_2x_left = ops::narrow(&stem_2x, 0, 0, 1)?;
        drop(feats);
        trace.lap("features");

        let eav = self
            .excitive_attention_volume
            .forward(&feat0_pair, &left_feats, trace)?;
        trace.lap("excitive hourglass");
        Ok(ExcitiveOut { eav, stem_2x_left })
    }
}

impl ExcitiveOut {
    /// The disparity loop of the networks on IGEV's volumes (GREAT-IGEV, GREAT-Selective):
    /// the combined geometry sampler over the excitive volumes, `iters` updates from the
    /// initial disparity (`step(net, geo, disp, name)` returns the increment and updates
    /// `net`), and the context upsampling of the last one with the mask features of
    /// `net[0]`. Traces every tap the official code exposes.
    #[allow(clippy::too_many_arguments)]
    pub fn iterate(
        self,
        net: &mut [Tensor; 3],
        cv_radius: usize,
        cv_levels: usize,
        iters: usize,
        upsampler: &crate::upsample::ContextUpsampler,
        mask_features: impl Fn(&Tensor) -> Result<Tensor>,
        mut step: impl FnMut(&mut [Tensor; 3], &Tensor, &Tensor, &mut Trace, &str) -> Result<Tensor>,
        trace: &mut Trace,
    ) -> Result<crate::network::StereoOutput> {
        let eav = self.eav;
        let sampler = great_volume::CombinedVolumeSampler::new(
            &eav.match_left,
            &eav.match_right,
            &eav.volume,
            cv_radius,
            cv_levels,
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
        let gru_memory = crate::update::GruLoopMemory::start();
        let mut disp = eav.init_disp.clone();
        for it in 0..iters {
            let name = format!("gru_iter{it}");
            let geo = sampler.lookup(&disp)?;
            if it == 0 && trace.enabled() {
                let (b, _, h, w) = disp.dims4("coords")?;
                trace.put(
                    format!("{name}.coords"),
                    &Tensor::from_fn(&[b, h, w, 1], |i| (i % w) as f32),
                );
            }
            trace.put(format!("{name}.disp_in"), &disp);
            trace.put(format!("{name}.geo_feat"), &geo);
            let upd = step(net, &geo, &disp, trace, &name)?;
            great_tensor::ops::add_(&mut disp, &upd)?;
            if trace.enabled() {
                for (i, n) in net.iter().enumerate() {
                    trace.put(format!("{name}.update_block.0.{i}"), n);
                }
                trace.put_with(format!("{name}.update_block.1"), || {
                    mask_features(&net[0]).ok()
                });
                trace.put(format!("{name}.update_block.2"), &upd);
                trace.put(format!("{name}.disp_out_lowres"), &disp);
            }
        }
        drop(gru_memory);
        let mask_feat = mask_features(&net[0])?;
        trace.lap("GRU iterations");
        let up = upsampler.forward(&disp, &mask_feat, &self.stem_2x_left)?;
        trace.lap("upsampling");
        trace.put(format!("gru_iter{}.disp_up", iters - 1), &up);
        Ok(crate::network::StereoOutput {
            disparity: up,
            low_res: eav.init_disp,
        })
    }
}
