//! GREAT-RAFT (`GREATStereo` of models/great_stereo/great_raft_stereo.py) in test mode:
//! RAFT-Stereo ([`crate::raft_stereo`]) with GREAT's Spatial and Matching Attention on its 1/4
//! matching features (`global_spatial_refiner`, `global_matching_refiner`) and 96-channel
//! features; the rest is RAFT-Stereo's blocks: the context network, the 3-level ConvGRU update
//! block with context biases, and the loop of [`RaftLoop`] (1-D all-pairs correlation
//! pyramid, lookups, convex upsampling).

use crate::context::ZqrContext;
use crate::cost_volumes::MatchingAttention;
use crate::encoder::BasicEncoder;
use crate::keys::{RAFT_KEYS, RAFT_POLICY};
use crate::layers::Norm;
use crate::network::{
    check_padded, normalize_image, Network, RunConfig, StereoModel, StereoOutput,
};
use crate::raft_loop::RaftLoop;
use crate::trace::Trace;
use crate::update::BasicRaftMultiUpdateBlock;
use crate::Result;
use great_tensor::{ops, Tensor};
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "great-raft",
    title: "GREAT-RAFT",
    repo: "JarvisLee0423/GREAT-Stereo",
    official: "models/great_stereo/great_raft_stereo.py",
    checkpoints: &[],
    default_iters: 32,
    keys: RAFT_KEYS,
    memory: crate::memory::MemoryModel::GREAT_RAFT,
    lean_memory: crate::memory::MemoryModel::GREAT_RAFT_LEAN,
    lean_gru: crate::bands::Banding::Rows(crate::memory::MemoryPlan::LEAN_GRU_ROWS_RAFT),
    variant_of: None,
    policy: RAFT_POLICY,
    build: |w, cfg| Ok(Box::new(GreatRaft::load(w, RaftConfig::from_run(cfg))?)),
};

/// Hyper-parameters of the official evaluator (great_raft_evaluator.sh).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RaftConfig {
    pub cv_radius: usize,
    /// Correlation levels read by the lookup (`cv_levels`; one more is built).
    pub cv_levels: usize,
    /// hidden = context channels at every GRU level.
    pub channels: usize,
    /// Matching feature channels (`BasicEncoder(out_channels=96)`).
    pub feature_channels: usize,
}

impl Default for RaftConfig {
    fn default() -> Self {
        Self {
            cv_radius: 4,
            cv_levels: 4,
            channels: 128,
            feature_channels: 96,
        }
    }
}

impl RaftConfig {
    /// The evaluator's values; GREAT-RAFT has no disparity range (max_disp only enters its
    /// training loss), so the run's max_disp does not change the network.
    pub fn from_run(_run: &RunConfig) -> Self {
        Self::default()
    }
}

/// Upsampling factor 2^n_downsample (n_downsample = 2).
const FACTOR: usize = 4;

/// GREAT-RAFT with its weights loaded (BatchNorm of the context network folded).
pub struct GreatRaft {
    cfg: RaftConfig,
    context: ZqrContext,
    fnet: BasicEncoder,
    matching: MatchingAttention,
    update_block: BasicRaftMultiUpdateBlock,
}

impl GreatRaft {
    /// Builds the network from `weights` (keys without `module.`).
    pub fn load(weights: &Weights, cfg: RaftConfig) -> Result<Self> {
        let vb = weights.pp("");
        let c = cfg.channels;
        Ok(Self {
            cfg,
            context: ZqrContext::load(&vb, c)?,
            fnet: BasicEncoder::load(&vb.pp("fnet"), cfg.feature_channels, Norm::Instance)?,
            matching: MatchingAttention::load(&vb, cfg.feature_channels)?,
            update_block: BasicRaftMultiUpdateBlock::load(
                &vb.pp("update_block"),
                c,
                cfg.cv_levels * (2 * cfg.cv_radius + 1),
                FACTOR,
            )?,
        })
    }

    pub fn config(&self) -> RaftConfig {
        self.cfg
    }

    /// RAFT-Stereo's iterations. Its smallest padded width is 64: at 32 the 1/4 volume has 8
    /// columns, its fourth level 1 and the fifth (built, never read) none, which the official
    /// code refuses in `avg_pool2d` (docs/reference.md, edge cases); so do we, before any
    /// compute.
    fn gru_loop(&self) -> RaftLoop {
        RaftLoop {
            cv_levels: self.cfg.cv_levels,
            cv_radius: self.cfg.cv_radius,
            factor: FACTOR,
            slow_fast: false,
        }
    }
}

impl StereoModel for GreatRaft {
    fn forward_padded(
        &self,
        left: Tensor,
        right: Tensor,
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput> {
        check_padded(&left, &right, iters)?;
        self.gru_loop()
            .check_width(NETWORK.title, left.shape()[3])?;
        let x = normalize_image(left);
        let plan = trace.plan();
        // fnet runs on [left, right] as one batch upstream; every op in it is per sample,
        // so the images go one at a time (its full-resolution maps are 64 x H x W each).
        let (pair, ctx) = crate::raft_loop::encoders_in_order(
            plan.features_first,
            trace,
            || {
                let fl = self.fnet.forward_planned(&x, &plan)?;
                let fr = self.fnet.forward_planned(&normalize_image(right), &plan)?;
                Ok(ops::cat(&[&fl, &fr], 0)?)
            },
            |trace| self.context.forward(&x, trace),
        )?;
        let (mut net, inp) = (ctx.net, ctx.inp);
        drop(x);
        // The encoders' full-resolution buffers kept for reuse would only add to the
        // matching attention's resident memory.
        great_tensor::release_spare_buffers();
        trace.put_pair("fnet", &pair)?;
        trace.lap("features");
        // The four attention blocks make the same sizes of tensors in turn: each one's
        // freed buffers serve the next (0.13 M fewer fresh pages per pair at 384x1248).
        // Not in IGEV / Selective: the heap's holes after the scope raised their peaks
        // (912 -> 1000 and 985 -> 1037 MiB), which come after this stage.
        let reuse = great_tensor::BufferReuse::start();
        let (match_left, match_right) = self.matching.forward(pair, trace, "")?;
        drop(reuse);
        trace.lap("matching attention");

        self.gru_loop().run(
            &self.update_block,
            match_left,
            match_right,
            &mut net,
            &inp,
            iters,
            trace,
        )
    }
}
