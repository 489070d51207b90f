//! GREAT-IGEV (`GREATStereo` of models/great_stereo/great_igev_stereo.py) in test mode:
//! IGEV-Stereo with GREAT's Spatial and Matching Attention on its 1/4 features and the
//! excitive (Volume Attention) hourglass in place of IGEV's geometry encoding volume.

use crate::context::ZqrContext;
use crate::features::ExcitiveFeatures;
use crate::keys::{EXCITIVE_POLICY, IGEV_KEYS};
use crate::network::{
    check_padded, normalize_image, Network, RunConfig, StereoModel, StereoOutput,
};
use crate::trace::Trace;
use crate::update::BasicMultiUpdateBlock;
use crate::upsample::ContextUpsampler;
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "great-igev",
    title: "GREAT-IGEV",
    repo: "JarvisLee0423/GREAT-Stereo",
    official: "models/great_stereo/great_igev_stereo.py",
    checkpoints: &[],
    default_iters: 32,
    keys: IGEV_KEYS,
    memory: crate::memory::MemoryModel::IGEV_FIT,
    variant_of: None,
    policy: EXCITIVE_POLICY,
    build: |w, cfg| Ok(Box::new(GreatIgev::load(w, IgevConfig::from_run(cfg))?)),
};

/// Hyper-parameters of the official evaluator (great_igev_evaluator.sh); GREAT-Selective
/// uses the same.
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

/// GREAT-IGEV with its weights loaded (BatchNorm folded).
pub struct GreatIgev {
    cfg: IgevConfig,
    front: ExcitiveFeatures,
    context: ZqrContext,
    update_block: BasicMultiUpdateBlock,
    upsampler: ContextUpsampler,
}

impl GreatIgev {
    /// Builds the network from `weights` (keys without `module.`).
    pub fn load(weights: &Weights, cfg: IgevConfig) -> Result<Self> {
        let cv_channels = cfg.check()?;
        let vb = weights.pp("");
        let c = cfg.channels;
        Ok(Self {
            cfg,
            front: ExcitiveFeatures::load(&vb, cfg.max_disp)?,
            context: ZqrContext::load(&vb, c)?,
            update_block: BasicMultiUpdateBlock::load(&vb.pp("update_block"), c, cv_channels)?,
            upsampler: ContextUpsampler::load(&vb)?,
        })
    }

    pub fn config(&self) -> IgevConfig {
        self.cfg
    }
}

impl StereoModel for GreatIgev {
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
        let (mut net, inp) = (crate::context::three(ctx.net)?, ctx.inp);
        trace.lap("context network");

        front.iterate(
            &mut net,
            self.cfg.cv_radius,
            self.cfg.cv_levels,
            iters,
            &self.upsampler,
            |n| self.update_block.mask_features(n),
            |net, geo, disp, trace, name| {
                self.update_block.forward(net, &inp, geo, disp, trace, name)
            },
            trace,
        )
    }
}
