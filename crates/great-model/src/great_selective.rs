//! GREAT-Selective (`GREATStereo` of models/great_stereo/great_selective_stereo.py) in test
//! mode: GREAT-IGEV's features, excitive attention volume and combined lookup, with
//! Selective-Stereo's update block (`BasicSelectiveMultiUpdateBlock`: a 1x1 and a 3x3 GRU
//! per level blended by the context's spatial attention, channel attention on the context,
//! no context_zqr_convs, mask features scaled by 0.25).

use crate::context::SelectiveContext;
use crate::features::ExcitiveFeatures;
use crate::great_igev::IgevConfig;
use crate::keys::{EXCITIVE_POLICY, SELECTIVE_KEYS};
use crate::registry::{check_padded, normalize_image, Network, StereoModel, StereoOutput};
use crate::trace::Trace;
use crate::update::BasicSelectiveMultiUpdateBlock;
use crate::upsample::ContextUpsampler;
use crate::Result;
use great_tensor::{ops, Tensor};
use great_volume::CombinedVolumeSampler;
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "great-selective",
    official: "models/great_stereo/great_selective_stereo.py",
    keys: SELECTIVE_KEYS,
    memory: crate::memory::MemoryModel::IGEV_FIT,
    policy: EXCITIVE_POLICY,
    build: |w, cfg| {
        Ok(Box::new(GreatSelective::load(
            w,
            IgevConfig::from_run(cfg),
        )?))
    },
};

/// GREAT-Selective with its weights loaded (BatchNorm folded). Its hyper-parameters are
/// GREAT-IGEV's (great_selective_evaluator.sh).
pub struct GreatSelective {
    cfg: IgevConfig,
    front: ExcitiveFeatures,
    context: SelectiveContext,
    update_block: BasicSelectiveMultiUpdateBlock,
    upsampler: ContextUpsampler,
}

impl GreatSelective {
    /// Builds the network from `weights` (keys without `module.`).
    pub fn load(weights: &Weights, cfg: IgevConfig) -> Result<Self> {
        let cv_channels = cfg.check()?;
        let vb = weights.pp("");
        let c = cfg.channels;
        Ok(Self {
            cfg,
            front: ExcitiveFeatures::load(&vb, cfg.max_disp)?,
            context: SelectiveContext::load(&vb, c)?,
            update_block: BasicSelectiveMultiUpdateBlock::load(
                &vb.pp("update_block"),
                c,
                cv_channels,
            )?,
            upsampler: ContextUpsampler::load(&vb)?,
        })
    }

    pub fn config(&self) -> IgevConfig {
        self.cfg
    }
}

impl StereoModel for GreatSelective {
    fn forward_padded(
        &self,
        left: &Tensor,
        right: &Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput> {
        check_padded(left, right, iters)?;
        let x = normalize_image(left);
        let pair = ops::cat(&[&x, &normalize_image(right)], 0)?;
        let front = self.front.forward(&pair, trace)?;
        drop(pair);
        let eav = front.eav;

        let ctx = self.context.forward(&x, trace)?;
        drop(x);
        let (mut net, inp, attn) = (ctx.net, ctx.inp, ctx.attn);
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
            }
            trace.put(format!("{name}.disp_in"), &disp);
            trace.put(format!("{name}.geo_feat"), &geo);
            let upd = self
                .update_block
                .forward(&mut net, &inp, &attn, &geo, &disp, trace, &name)?;
            ops::add_(&mut disp, &upd)?;
            if trace.enabled() {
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
        let up = self
            .upsampler
            .forward(&disp, &mask_feat, &front.stem_2x_left)?;
        trace.lap("upsampling");
        trace.put(format!("gru_iter{}.disp_up", iters - 1), &up);
        Ok(StereoOutput {
            disparity: up,
            low_res: eav.init_disp,
        })
    }
}
