//! GREAT-Selective (`GREATStereo` of models/great_stereo/great_selective_stereo.py) in test
//! mode: GREAT-IGEV's features, excitive attention volume and combined lookup, with
//! Selective-Stereo's update block (`BasicSelectiveMultiUpdateBlock`: a 1x1 and a 3x3 GRU
//! per level blended by the context's spatial attention, channel attention on the context,
//! no context_zqr_convs, mask features scaled by 0.25).

use crate::context::SelectiveContext;
use crate::features::ExcitiveFeatures;
use crate::great_igev::IgevConfig;
use crate::keys::{EXCITIVE_POLICY, SELECTIVE_KEYS};
use crate::network::{check_padded, normalize_image, Network, StereoModel, StereoOutput};
use crate::trace::Trace;
use crate::update::BasicSelectiveMultiUpdateBlock;
use crate::upsample::ContextUpsampler;
use crate::Result;
use great_tensor::{ops, Tensor};
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "great-selective",
    title: "GREAT-Selective",
    repo: "JarvisLee0423/GREAT-Stereo",
    official: "models/great_stereo/great_selective_stereo.py",
    checkpoints: &[],
    default_iters: 32,
    keys: SELECTIVE_KEYS,
    memory: crate::memory::MemoryModel::IGEV_FIT,
    variant_of: None,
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

        let ctx = self.context.forward(&x, trace)?;
        drop(x);
        let (mut net, attn) = (ctx.net, ctx.attn);
        let mut inp = Some(ctx.inp);
        let mut contexts = Vec::new();
        trace.lap("context network");

        front.iterate(
            &mut net,
            self.cfg.cv_radius,
            self.cfg.cv_levels,
            iters,
            &self.upsampler,
            |n| self.update_block.mask_features(n),
            |net, geo, disp, trace, name| {
                // The context maps' share of the GRUs, once, at the first iteration: after
                // the cost volume is freed, so that these maps do not add to its peak.
                if let Some(inp) = inp.take() {
                    contexts = self.update_block.contexts(&inp)?;
                }
                self.update_block
                    .forward(net, &contexts, &attn, geo, disp, trace, name)
            },
            trace,
        )
    }
}
