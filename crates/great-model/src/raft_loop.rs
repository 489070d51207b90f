//! The iterations RAFT-Stereo and GREAT-RAFT share (the second of `raft_stereo.py`'s forward,
//! after the features): the all-pairs correlation pyramid of the matching features, coords0
//! and coords1, per iteration a lookup at coords1 and an update block step (with RAFT-Stereo's
//! optional slow-fast GRU pass), delta_flow[:, 1] = 0, and after the last iteration the convex
//! upsampling of the low-resolution flow. GREAT-RAFT differs only in what comes before (its
//! attention on the matching features) and in its GRU names.

use crate::network::{StereoOutput, PAD_MULTIPLE};
use crate::trace::Trace;
use crate::update::BasicRaftMultiUpdateBlock;
use crate::upsample::convex_upsample;
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use great_volume::CorrPyramid;

/// The RAFT family's two encoders in the plan's order (`features_first`: the feature
/// network's 1/4 maps then wait while the context network runs, instead of the context's
/// outputs while the feature network holds its full-resolution maps), each stage lapped.
pub(crate) fn encoders_in_order<F, C>(
    features_first: bool,
    trace: &mut Trace,
    features: impl FnOnce() -> Result<F>,
    context: impl FnOnce(&mut Trace) -> Result<C>,
) -> Result<(F, C)> {
    if features_first {
        let f = features()?;
        trace.lap("features");
        let c = context(trace)?;
        trace.lap("context network");
        return Ok((f, c));
    }
    let c = context(trace)?;
    trace.lap("context network");
    Ok((features()?, c))
}

/// The loop's settings: correlation levels and radius, the upsampling factor
/// 2^n_downsample, and RAFT-Stereo's `slow_fast_gru`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RaftLoop {
    pub cv_levels: usize,
    pub cv_radius: usize,
    pub factor: usize,
    pub slow_fast: bool,
}

impl RaftLoop {
    /// Smallest padded width the correlation pyramid allows: it is built by `cv_levels`
    /// halvings of the 1/factor width (one level more than is read), and the official
    /// `avg_pool2d` fails ("Output size is too small") on a 1-column level, so the 1/factor
    /// width must be at least 2^cv_levels (GREAT-RAFT, RAFT-Stereo: 64; RAFT-Stereo realtime
    /// at 1/8: 128).
    pub fn min_padded_width(&self) -> usize {
        self.factor << self.cv_levels
    }

    /// Refuses, before any compute, a padded width the official code fails on.
    pub fn check_width(&self, title: &str, padded_width: usize) -> Result<()> {
        let min = self.min_padded_width();
        if padded_width < min {
            return Err(ModelError::Input(format!(
                "{title} needs images wider than {} pixels (padded width at least {min}): at padded width {padded_width} its correlation pyramid runs out of columns",
                min - PAD_MULTIPLE
            )));
        }
        Ok(())
    }

    /// The iterations from the matching features to the output: `net` (hidden states, finest
    /// first) is updated in place; returns the disparity `-flow_up[:, :1]` at the padded
    /// size and the final low-resolution x-flow.
    ///
    /// # Shapes
    /// match_left, match_right `[1, C, H/f, W/f]`, net per level `[1, 128, H/f/2^l, W/f/2^l]`,
    /// inp per level `[cz, cr, cq]` of the same shapes -> disparity `[1, 1, H, W]`, low_res
    /// `[1, 1, H/f, W/f]`
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        update_block: &BasicRaftMultiUpdateBlock,
        match_left: Tensor,
        match_right: Tensor,
        net: &mut [Tensor],
        inp: &[Vec<Tensor>],
        iters: usize,
        trace: &mut Trace,
    ) -> Result<StereoOutput> {
        // The lean plan's pyramid keeps the features and computes each lookup's
        // correlations on the fly (the same bits, no stored levels).
        let corr = if trace.plan().lean_lookups && !trace.enabled() {
            CorrPyramid::new_lean(match_left, match_right, self.cv_levels, self.cv_radius)?
        } else {
            CorrPyramid::new(&match_left, &match_right, self.cv_levels, self.cv_radius)?
        };
        if trace.enabled() {
            for (i, t) in corr.levels().iter().enumerate() {
                trace.put(format!("cv.cost_volume_pyramid.{i}"), t);
            }
        }
        let (_, _, h, w) = net
            .first()
            .ok_or_else(|| ModelError::Input("RaftLoop: no hidden states".into()))?
            .dims4("RaftLoop")?;
        // coords0 / coords1 x (absolute columns); their y halves stay equal, since
        // delta_flow[:, 1] is forced to 0, so the flow's y channel is exactly 0.
        let coords0 = Tensor::from_fn(&[1, 1, h, w], |i| (i % w) as f32);
        let mut coords1 = coords0.clone();
        let gru_memory = crate::update::GruLoopMemory::start(&trace.plan());
        for it in 0..iters {
            // Progress, and the caller's cancellation (Ctrl-C in Python), once per iteration.
            trace.iteration(it, iters)?;
            let name = format!("gru_iter{it}");
            let cv = corr.lookup(&coords1)?;
            let flow_x = ops::sub(&coords1, &coords0)?;
            let flow = ops::cat(&[&flow_x, &Tensor::zeros(&[1, 1, h, w])], 1)?;
            if trace.enabled() {
                let y = Tensor::from_fn(&[1, 1, h, w], |i| (i / w) as f32);
                trace.put(format!("{name}.coords1"), &ops::cat(&[&coords1, &y], 1)?);
                trace.put(format!("{name}.geo_feat"), &cv);
                trace.put(format!("{name}.flow_in"), &flow);
            }
            if self.slow_fast {
                update_block.slow_fast(net, inp)?;
            }
            let cv = crate::update::Lookup::Whole(cv);
            let delta_x = update_block.forward(net, inp, &cv, &flow, trace, &name)?;
            // delta_flow[:, 1] = 0; coords1 = coords1 + delta_flow.
            ops::add_(&mut coords1, &delta_x)?;
            if trace.enabled() {
                for (i, n) in net.iter().enumerate() {
                    trace.put(format!("{name}.update_block.0.{i}"), n);
                }
                trace.put_with(format!("{name}.update_block.1"), || {
                    update_block.mask(&net[0]).ok()
                });
                let delta_y = update_block.delta_y(&net[0])?;
                trace.put(
                    format!("{name}.update_block.2"),
                    &ops::cat(&[&delta_x, &delta_y], 1)?,
                );
                let fx = ops::sub(&coords1, &coords0)?;
                let zeros = Tensor::zeros(&[1, 1, h, w]);
                trace.put(
                    format!("{name}.flow_out_lowres"),
                    &ops::cat(&[&fx, &zeros], 1)?,
                );
            }
        }
        drop(gru_memory);
        let flow_x = ops::sub(&coords1, &coords0)?;
        let mask = update_block.mask_banded(&net[0], trace.plan().gru_bands)?;
        trace.lap("GRU iterations");
        // Convex upsampling is per channel: the x channel alone gives flow_up[:, :1].
        let up = convex_upsample(&flow_x, &mask, self.factor)?;
        let disparity = up.map(|v| -v);
        trace.lap("upsampling");
        trace.put(format!("gru_iter{}.disp_up", iters - 1), &disparity);
        Ok(StereoOutput {
            disparity,
            low_res: flow_x,
        })
    }
}
