//! IGEV-Stereo (`IGEVStereo` of gangweiX/IGEV, IGEV-Stereo/core/igev_stereo.py) in test
//! mode, and the network skeleton GREAT-IGEV shares with it: the trunk, a cost volume, the
//! BatchNorm context network with `context_zqr_convs`, `BasicMultiUpdateBlock` and the
//! context upsampling. [`IgevStereo`] is generic over the cost volume: IGEV's geometry
//! encoding volume here, GREAT's excitive attention volume in [`crate::great_igev`].

use crate::context::ZqrContext;
use crate::cost_volumes::GeometryEncodingVolume;
use crate::features::{CostVolume, IgevFront};
use crate::keys::{IGEV_FAMILY_POLICY, IGEV_STEREO_KEYS};
use crate::network::{Network, RunConfig, StereoModel, StereoOutput};
use crate::trace::Trace;
use crate::update::BasicMultiUpdateBlock;
use crate::upsample::ContextUpsampler;
use crate::{ModelError, Result};
use great_tensor::Tensor;
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "igev-stereo",
    title: "IGEV-Stereo",
    repo: "gangweiX/IGEV",
    official: "IGEV-Stereo/core/igev_stereo.py",
    // The README names sceneflow.pth; the other three are the files of its Google Drive.
    checkpoints: &[
        "sceneflow.pth",
        "kitti15.pth",
        "middlebury.pth",
        "eth3d.pth",
    ],
    default_iters: 32,
    variant_of: None,
    keys: IGEV_STEREO_KEYS,
    memory: crate::memory::MemoryModel::IGEV_STEREO,
    lean_memory: crate::memory::MemoryModel::IGEV_STEREO_LEAN,
    lean_gru: crate::bands::Banding::Rows(crate::memory::MemoryPlan::LEAN_GRU_ROWS_VOLUME),
    policy: IGEV_FAMILY_POLICY,
    build: |w, cfg| {
        Ok(Box::new(IgevStereo::<GeometryEncodingVolume>::load(
            w,
            IgevConfig::from_run(cfg),
        )?))
    },
};

/// Hyper-parameters of the evaluation scripts of the IGEV family (IGEV-Stereo's
/// evaluate_stereo.py, Selective-IGEV's, GREAT's great_igev / great_selective evaluators).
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

impl IgevConfig {
    /// The evaluator's values with the run's max_disp.
    pub fn from_run(run: &RunConfig) -> Self {
        Self {
            max_disp: run.max_disp,
            ..Self::default()
        }
    }

    /// max_disp must be a positive multiple of 32; returns the lookup's channel count.
    pub(crate) fn check(&self) -> Result<usize> {
        if self.max_disp == 0 || !self.max_disp.is_multiple_of(32) {
            return Err(ModelError::Input(format!(
                "max disparity must be a positive multiple of 32 (the volume is halved three times at 1/4 resolution), got {}",
                self.max_disp
            )));
        }
        Ok(self.cv_levels * (2 * self.cv_radius + 1) * (8 + 1))
    }
}

/// IGEV-Stereo on the cost volume `V` (BatchNorm folded).
pub struct IgevStereo<V> {
    cfg: IgevConfig,
    front: IgevFront<V>,
    context: ZqrContext,
    update_block: BasicMultiUpdateBlock,
    upsampler: ContextUpsampler,
}

impl<V: CostVolume> IgevStereo<V> {
    /// Builds the network from `weights` (keys without `module.`).
    pub fn load(weights: &Weights, cfg: IgevConfig) -> Result<Self> {
        let cv_channels = cfg.check()?;
        let vb = weights.pp("");
        let c = cfg.channels;
        Ok(Self {
            cfg,
            front: IgevFront::load(&vb, cfg.max_disp)?,
            context: ZqrContext::load(&vb, c)?,
            update_block: BasicMultiUpdateBlock::load(&vb.pp("update_block"), c, cv_channels)?,
            upsampler: ContextUpsampler::load(&vb)?,
        })
    }

    pub fn config(&self) -> IgevConfig {
        self.cfg
    }
}

impl<V: CostVolume> StereoModel for IgevStereo<V> {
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
        let (net, inp) = (crate::context::three(ctx.net)?, ctx.inp);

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
                update_block.forward(net, &inp, geo, disp, trace, name)
            },
            trace,
        )
    }
}
