//! GREAT-IGEV (`GREATStereo` of models/great_stereo/great_igev_stereo.py) in test mode:
//! IGEV-Stereo with GREAT's Spatial and Matching Attention on its 1/4 features and the
//! excitive (Volume Attention) hourglass in place of IGEV's geometry encoding volume.

use crate::context::ZqrContext;
use crate::features::ExcitiveFeatures;
use crate::keys::{EXCITIVE_POLICY, IGEV_KEYS};
use crate::registry::{
    check_padded, normalize_image, Network, RunConfig, StereoModel, StereoOutput,
};
use crate::trace::Trace;
use crate::update::BasicMultiUpdateBlock;
use crate::upsample::ContextUpsampler;
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use great_volume::CombinedVolumeSampler;
use great_weights::Weights;

/// The registry entry.
pub const NETWORK: Network = Network {
    name: "great-igev",
    official: "models/great_stereo/great_igev_stereo.py",
    keys: IGEV_KEYS,
    memory: crate::memory::MemoryModel::IGEV_FIT,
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
        let eav = front.eav;

        let ctx = self.context.forward(&x, trace)?;
        drop(x);
        let (mut net, inp) = (ctx.net, ctx.inp);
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
                .forward(&mut net, &inp, &geo, &disp, trace, &name)?;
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
