//! RAFT-Stereo (`RAFTStereo` of princeton-vl/RAFT-Stereo core/raft_stereo.py) in test mode,
//! the baseline GREAT-RAFT ([`crate::great_raft`]) builds on: the context network
//! (`MultiBasicEncoder`, heads `outputs08/16/32`) and `context_zqr_convs`, a 256-channel
//! InstanceNorm `BasicEncoder` on both images (or, with the shared backbone, `conv2` on the
//! context network's trunk output of both), then the loop GREAT-RAFT runs too
//! ([`RaftLoop`]: all-pairs correlation pyramid, ConvGRU update block `gru08/16/32`, convex
//! upsampling). Its settings ([`RaftStereoConfig`]) cover the three released models:
//! this file's entry (raftstereo-{sceneflow,middlebury,eth3d}.pth),
//! [`crate::raft_stereo_realtime`] and [`crate::raft_stereo_rvc`].

use crate::context::ZqrContext;
use crate::encoder::{BasicEncoder, MultiEncoderSpec, ResidualBlock};
use crate::keys::{RAFT_STEREO_KEYS, RAFT_STEREO_POLICY};
use crate::layers::{Conv2d, Norm};
use crate::network::{
    check_padded, normalize_image, Network, RunConfig, StereoModel, StereoOutput,
};
use crate::raft_loop::RaftLoop;
use crate::trace::Trace;
use crate::update::{BasicRaftMultiUpdateBlock, RAFT_STEREO_GRUS};
use crate::Result;
use great_tensor::Tensor;
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "raft-stereo",
    title: "RAFT-Stereo",
    repo: "princeton-vl/RAFT-Stereo",
    official: "core/raft_stereo.py",
    checkpoints: &[
        "raftstereo-sceneflow.pth",
        "raftstereo-middlebury.pth",
        "raftstereo-eth3d.pth",
    ],
    default_iters: 32,
    keys: RAFT_STEREO_KEYS,
    policy: RAFT_STEREO_POLICY,
    memory: crate::memory::MemoryModel::RAFT_STEREO,
    lean_memory: crate::memory::MemoryModel::RAFT_STEREO_LEAN,
    lean_gru: crate::bands::Banding::Rows(crate::memory::MemoryPlan::LEAN_GRU_ROWS_RAFT),
    variant_of: None,
    build: |w, cfg| RaftStereoConfig::RAFT_STEREO.build(w, cfg),
};

/// The arguments of the official model (demo.py / evaluate_stereo.py; mixed precision off,
/// corr_implementation "reg").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RaftStereoConfig {
    /// The model's name in messages.
    pub title: &'static str,
    /// hidden_dims (all levels equal) = context channels.
    pub hidden: usize,
    pub n_downsample: usize,
    pub n_gru_layers: usize,
    pub corr_levels: usize,
    pub corr_radius: usize,
    /// `context_norm`: [`Norm::Batch`] or [`Norm::Instance`].
    pub context_norm: Norm,
    /// The matching features from the context network's trunk (`conv2`) instead of `fnet`.
    pub shared_backbone: bool,
    pub slow_fast_gru: bool,
}

impl RaftStereoConfig {
    /// raftstereo-{sceneflow,middlebury,eth3d}.pth: the defaults.
    pub const RAFT_STEREO: Self = Self {
        title: "RAFT-Stereo",
        hidden: 128,
        n_downsample: 2,
        n_gru_layers: 3,
        corr_levels: 4,
        corr_radius: 4,
        context_norm: Norm::Batch,
        shared_backbone: false,
        slow_fast_gru: false,
    };

    /// Builds the model these settings describe (the run's max_disp is not read: RAFT-Stereo
    /// has no disparity range).
    pub fn build(self, weights: &Weights, _run: &RunConfig) -> Result<Box<dyn StereoModel>> {
        Ok(Box::new(RaftStereo::load(weights, self)?))
    }

    /// Upsampling factor 2^n_downsample.
    pub fn factor(&self) -> usize {
        1 << self.n_downsample
    }

    fn gru_loop(&self) -> RaftLoop {
        RaftLoop {
            cv_levels: self.corr_levels,
            cv_radius: self.corr_radius,
            factor: self.factor(),
            slow_fast: self.slow_fast_gru,
        }
    }
}

/// `conv2` of the shared backbone: `Sequential(ResidualBlock(128, 128, "instance"),
/// Conv2d(128, 256, 3, padding=1))` on the context network's trunk output.
struct SharedBackboneHead {
    block: ResidualBlock,
    conv: Conv2d,
}

impl SharedBackboneHead {
    fn load(root: &great_weights::WeightPath<'_>) -> Result<Self> {
        let vb = root.pp("conv2");
        Ok(Self {
            block: ResidualBlock::load(&vb.pp(0), 128, 128, 1, Norm::Instance)?,
            conv: Conv2d::square(&vb.pp(1), 128, 256, 3, 1, 1, true)?,
        })
    }

    /// # Shapes
    /// `[N, 128, h, w] -> [N, 256, h, w]`
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(&self.block.forward(x)?)
    }
}

/// Where the matching features come from.
enum MatchFeatures {
    /// `fnet = BasicEncoder(256, "instance", n_downsample)`.
    Fnet(Box<BasicEncoder>),
    /// `conv2` on the context network's trunk (`shared_backbone`).
    Shared(Box<SharedBackboneHead>),
}

/// RAFT-Stereo with its weights loaded (BatchNorm of the context network folded).
pub struct RaftStereo {
    cfg: RaftStereoConfig,
    context: ZqrContext,
    features: MatchFeatures,
    update_block: BasicRaftMultiUpdateBlock,
}

impl RaftStereo {
    /// Builds the network from `weights` (keys without `module.`).
    pub fn load(weights: &Weights, cfg: RaftStereoConfig) -> Result<Self> {
        let vb = weights.pp("");
        let c = cfg.hidden;
        let spec = MultiEncoderSpec {
            norm: cfg.context_norm,
            n_downsample: cfg.n_downsample,
            head_names: ["outputs08", "outputs16", "outputs32"],
            levels: cfg.n_gru_layers,
            ..MultiEncoderSpec::great(c)
        };
        let features = if cfg.shared_backbone {
            MatchFeatures::Shared(Box::new(SharedBackboneHead::load(&vb)?))
        } else {
            MatchFeatures::Fnet(Box::new(BasicEncoder::load_downsample(
                &vb.pp("fnet"),
                256,
                Norm::Instance,
                cfg.n_downsample,
            )?))
        };
        Ok(Self {
            cfg,
            context: ZqrContext::load_spec(&vb, &spec)?,
            features,
            update_block: BasicRaftMultiUpdateBlock::load_named(
                &vb.pp("update_block"),
                c,
                cfg.corr_levels * (2 * cfg.corr_radius + 1),
                cfg.factor(),
                RAFT_STEREO_GRUS,
                cfg.n_gru_layers,
            )?,
        })
    }

    pub fn config(&self) -> RaftStereoConfig {
        self.cfg
    }
}

impl StereoModel for RaftStereo {
    fn forward_padded(
        &self,
        left: Tensor,
        right: Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput> {
        check_padded(&left, &right, iters)?;
        let gru_loop = self.cfg.gru_loop();
        gru_loop.check_width(self.cfg.title, left.shape()[3])?;
        let x = normalize_image(left);
        // Both images go through the feature network (or the shared trunk) one at a time:
        // every op in it is per sample, as upstream's batch of two.
        let (ctx, fmap1, fmap2) = match &self.features {
            MatchFeatures::Fnet(fnet) => {
                let plan = trace.plan();
                let ((fmap1, fmap2), ctx) = crate::raft_loop::encoders_in_order(
                    plan.features_first,
                    trace,
                    || {
                        let fmap1 = fnet.forward_planned(&x, &plan)?;
                        Ok((fmap1, fnet.forward_planned(&normalize_image(right), &plan)?))
                    },
                    |trace| self.context.forward(&x, trace),
                )?;
                drop(x);
                (ctx, fmap1, fmap2)
            }
            MatchFeatures::Shared(conv2) => {
                let cnet = self.context.cnet();
                let trunk = cnet.trunk_planned(&x, &trace.plan())?;
                drop(x);
                let ctx = self.context.from_trunk(&trunk, trace)?;
                trace.lap("context network");
                let fmap1 = conv2.forward(&trunk)?;
                drop(trunk);
                let right = normalize_image(right);
                let fmap2 = conv2.forward(&cnet.trunk_planned(&right, &trace.plan())?)?;
                (ctx, fmap1, fmap2)
            }
        };
        // The encoders' full-resolution buffers kept for reuse are not needed in the loop.
        great_tensor::release_spare_buffers();
        trace.put("fmap1", &fmap1);
        trace.put("fmap2", &fmap2);
        trace.lap("features");
        let (mut net, inp) = (ctx.net, ctx.inp);
        gru_loop.run(
            &self.update_block,
            fmap1,
            fmap2,
            &mut net,
            &inp,
            iters,
            trace,
        )
    }
}
