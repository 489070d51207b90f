//! Selective-IGEV (`IGEVStereo` of Windsrain/Selective-Stereo,
//! Selective-IGEV/core/igev_stereo.py) in test mode, and the skeleton GREAT-Selective shares
//! with it: IGEV-Stereo's trunk and a cost volume, with Selective-Stereo's update block
//! (`BasicSelectiveMultiUpdateBlock`: a 1x1 and a 3x3 GRU per level blended by the context's
//! spatial attention `sam`, channel attention `cam` on the context, no context_zqr_convs,
//! mask features scaled by 0.25). [`SelectiveIgev`] is generic over the cost volume: IGEV's
//! geometry encoding volume here, GREAT's excitive attention volume in
//! [`crate::great_selective`].

use crate::context::SelectiveContext;
use crate::cost_volumes::GeometryEncodingVolume;
use crate::features::{CostVolume, IgevFront};
use crate::igev_stereo::IgevConfig;
use crate::keys::{IGEV_FAMILY_POLICY, SELECTIVE_IGEV_KEYS};
use crate::network::{Network, StereoModel, StereoOutput};
use crate::trace::Trace;
use crate::update::BasicSelectiveMultiUpdateBlock;
use crate::upsample::ContextUpsampler;
use crate::Result;
use great_tensor::Tensor;
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "selective-igev",
    title: "Selective-IGEV",
    repo: "Windsrain/Selective-Stereo",
    official: "Selective-IGEV/core/igev_stereo.py",
    // As its README names them (evaluation and the Middlebury demo).
    checkpoints: &["sceneflow.pth", "middlebury_finetune.pth"],
    default_iters: 32,
    variant_of: None,
    keys: SELECTIVE_IGEV_KEYS,
    memory: crate::memory::MemoryModel::SELECTIVE_IGEV,
    lean_memory: crate::memory::MemoryModel::SELECTIVE_IGEV_LEAN,
    lean_gru: crate::bands::Banding::Rows(crate::memory::MemoryPlan::LEAN_GRU_ROWS_VOLUME),
    policy: IGEV_FAMILY_POLICY,
    build: |w, cfg| {
        Ok(Box::new(SelectiveIgev::<GeometryEncodingVolume>::load(
            w,
            IgevConfig::from_run(cfg),
        )?))
    },
};

/// Selective-IGEV on the cost volume `V` (BatchNorm folded). Its hyper-parameters are
/// IGEV-Stereo's.
pub struct SelectiveIgev<V> {
    cfg: IgevConfig,
    front: IgevFront<V>,
    context: SelectiveContext,
    update_block: BasicSelectiveMultiUpdateBlock,
    upsampler: ContextUpsampler,
}

impl<V: CostVolume> SelectiveIgev<V> {
    /// Builds the network from `weights` (keys without `module.`).
    pub fn load(weights: &Weights, cfg: IgevConfig) -> Result<Self> {
        let cv_channels = cfg.check()?;
        let vb = weights.pp("");
        let c = cfg.channels;
        Ok(Self {
            cfg,
            front: IgevFront::load(&vb, cfg.max_disp)?,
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

impl<V: CostVolume> StereoModel for SelectiveIgev<V> {
    fn forward_padded(
        &self,
        left: Tensor,
        right: Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput> {
        let (front, ctx) = self
            .front
            .forward_with_context(left, right, iters, trace, |x, t| self.context.forward(x, t))?;
        let (net, attn) = (ctx.net, ctx.attn);
        let mut inp = Some(ctx.inp);
        let mut contexts = Vec::new();
        let update_block = &self.update_block;

        front.iterate(
            net,
            self.cfg.cv_radius,
            self.cfg.cv_levels,
            iters,
            &self.upsampler,
            |n| update_block.mask_features(n),
            // The context moves into the step, which the loop drops before the upsampling.
            move |net, geo, disp, trace, name| {
                // The context maps' share of the GRUs, once, at the first iteration: after
                // the cost volume is freed, so that these maps do not add to its peak.
                if let Some(inp) = inp.take() {
                    let banded = !trace.enabled()
                        && !update_block
                            .fine_bands(net[0].dim(2)?, trace.plan().gru_bands)
                            .is_empty();
                    contexts = update_block.contexts(inp, banded)?;
                }
                update_block.forward(net, &contexts, &attn, geo, disp, trace, name)
            },
            trace,
        )
    }
}
