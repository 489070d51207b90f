//! What the IGEV family (IGEV-Stereo, Selective-IGEV, GREAT-IGEV, GREAT-Selective) computes
//! before and around its GRU iterations, under the same top-level module names in all four:
//! the trunk ([`IgevTrunk`]: `feature`, `stem_2`, `stem_4`, the MobileNetV2 feature pyramid
//! with the image stems), then a [`CostVolume`] on it (IGEV's geometry encoding volume or
//! GREAT's `excitive_attention_volume`), then the GRU loop over the combined lookup
//! ([`IgevFrontOut::iterate`]).

use crate::cost_volumes::LookupVolumes;
use crate::layers::{BasicConv, Conv2d};
use crate::mobilenet::Mobilenetv2Encoder;
use crate::network::{check_padded, normalize_image};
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
        crate::layers::instance_norm_act_(&mut y, crate::layers::Act::Relu)?;
        Ok(y)
    }
}

/// The volumes the IGEV-family lookup reads, and what the update loop needs besides them.
pub struct IgevFrontOut<'a> {
    pub volumes: LookupVolumes,
    /// The left image's `stem_2x` `[1, 32, H/2, W/2]`, for the context upsampling.
    stem_2x_left: LeftStem<'a>,
}

/// The left image's `stem_2x` for the upsampling: held, or (the lean plan) recomputed
/// at the end from the normalised left image, which is 3 channels at full resolution
/// where the stem is 32 at half (72 against 192 MB at Middlebury-F).
enum LeftStem<'a> {
    Held(Tensor),
    Later { image: Tensor, stem: &'a Stem },
}

impl LeftStem<'_> {
    fn get(self) -> Result<Tensor> {
        match self {
            Self::Held(t) => Ok(t),
            // The op the trunk ran on this image alone (forward_one_by_one): the same bits.
            Self::Later { image, stem } => stem.forward(&image),
        }
    }
}

/// What the trunk hands the cost volume.
pub struct TrunkOut {
    /// The left and right 1/4 features with the `stem_4x` channels, `[2, 96, H/4, W/4]`.
    pub feat0_pair: Tensor,
    /// The left features at 1/4 (= `feat0_pair[0]`), 1/8, 1/16, 1/32.
    pub left_feats: Vec<Tensor>,
    /// The left image's `stem_2x`.
    pub stem_2x_left: Tensor,
}

/// `feature` + `stem_2` + `stem_4`: IGEV-Stereo's trunk, the same modules in all four
/// networks of the IGEV family (IGEV-Stereo, Selective-IGEV, GREAT-IGEV, GREAT-Selective).
pub struct IgevTrunk {
    feature: Mobilenetv2Encoder,
    stem_2: Stem,
    stem_4: Stem,
}

impl IgevTrunk {
    /// From the model root.
    pub fn load(root: &WeightPath<'_>) -> Result<Self> {
        Ok(Self {
            feature: Mobilenetv2Encoder::load(&root.pp("feature"))?,
            stem_2: Stem::load(&root.pp("stem_2"), 3, 32)?,
            stem_4: Stem::load(&root.pp("stem_4"), 32, 48)?,
        })
    }

    /// Left and right run as one batch of two through the trunk and the stems (every op
    /// there is per sample).
    ///
    /// # Shapes
    /// pair: the normalised left and right images on the batch axis `[2, 3, H, W]`
    pub fn forward(&self, pair: &Tensor, trace: &mut Trace) -> Result<TrunkOut> {
        let feats = self.feature.forward(pair, trace)?;
        let stem_2x = self.stem_2.forward(pair)?;
        let stem_4x = self.stem_4.forward(&stem_2x)?;
        self.assemble(feats, stem_2x, stem_4x, trace)
    }

    /// [`IgevTrunk::forward`] on the left and then the right image: every op is per
    /// sample, so the same bits with half the full- and half-resolution maps at a time.
    pub fn forward_one_by_one(
        &self,
        left: &Tensor,
        right: &Tensor,
        trace: &mut Trace,
    ) -> Result<TrunkOut> {
        let one = |x: &Tensor, trace: &mut Trace| -> Result<(Vec<Tensor>, Tensor, Tensor)> {
            let feats = self.feature.forward(x, trace)?;
            let stem_2x = self.stem_2.forward(x)?;
            let stem_4x = self.stem_4.forward(&stem_2x)?;
            Ok((feats, stem_2x, stem_4x))
        };
        let (fl, s2l, s4l) = one(left, trace)?;
        let (fr, s2r, s4r) = one(right, trace)?;
        let feats = fl
            .iter()
            .zip(&fr)
            .map(|(l, r)| ops::cat(&[l, r], 0))
            .collect::<great_tensor::Result<Vec<_>>>()?;
        drop((fl, fr));
        // Only the left image's stem_2x is kept (the context upsampling's), so the pair of
        // them is made only where a trace asks for it.
        let stem_2x = if trace.enabled() {
            ops::cat(&[&s2l, &s2r], 0)?
        } else {
            drop(s2r);
            s2l
        };
        let stem_4x = ops::cat(&[&s4l, &s4r], 0)?;
        self.assemble(feats, stem_2x, stem_4x, trace)
    }

    fn assemble(
        &self,
        feats: Vec<Tensor>,
        stem_2x: Tensor,
        stem_4x: Tensor,
        trace: &mut Trace,
    ) -> Result<TrunkOut> {
        trace.put_pair("stem_2x", &stem_2x)?;
        trace.put_pair("stem_4x", &stem_4x)?;
        let mut left_feats = Vec::with_capacity(4);
        for (i, f) in feats.iter().enumerate() {
            trace.put_pair(&format!("feature.{i}"), f)?;
            let (l, r) = split_pair(f, "feature pyramid")?;
            trace.put(format!("feature.left.{i}"), &l);
            trace.put(format!("feature.right.{i}"), &r);
            left_feats.push(l);
        }
        let feat0_pair = ops::cat(&[&feats[0], &stem_4x], 1)?;
        left_feats[0] = ops::narrow(&feat0_pair, 0, 0, 1)?;
        let stem_2x_left = ops::narrow(&stem_2x, 0, 0, 1)?;
        drop(feats);
        trace.lap("features");
        Ok(TrunkOut {
            feat0_pair,
            left_feats,
            stem_2x_left,
        })
    }
}

/// The left and right halves of a pair batched on axis 0 (`[2, ...]` -> two `[1, ...]`).
pub(crate) fn split_pair(x: &Tensor, what: &str) -> Result<(Tensor, Tensor)> {
    let mut halves = ops::split(x, &[1, 1], 0)?.into_iter();
    match (halves.next(), halves.next()) {
        (Some(l), Some(r)) => Ok((l, r)),
        _ => Err(crate::ModelError::Input(format!(
            "{what} needs a left/right pair"
        ))),
    }
}

/// The cost volume of an IGEV-family network, built on the trunk's features: IGEV's
/// geometry encoding volume or GREAT's excitive attention volume.
pub trait CostVolume: Send + Sync + Sized {
    /// The `--timings` stage name.
    const STAGE: &'static str;

    /// From the model root, for `max_disp` at full resolution.
    fn load(root: &WeightPath<'_>, max_disp: usize) -> Result<Self>;

    /// # Shapes
    /// feat0_pair `[2, 96, H/4, W/4]`, left_feats the left features at 1/4 .. 1/32 ->
    /// match features `[1, C, H/4, W/4]` each, volume `[1, 8, D, H/4, W/4]`, init disparity
    /// `[1, 1, H/4, W/4]`
    /// `feat0_pair` is consumed: each volume drops it once its match features are made
    /// (at Middlebury-F it is 288 MB the volume stages need not hold).
    fn forward(
        &self,
        feat0_pair: Tensor,
        left_feats: &[Tensor],
        trace: &mut Trace,
    ) -> Result<LookupVolumes>;
}

/// The trunk and a cost volume: everything before the GRU loop but the context network.
pub struct IgevFront<V> {
    trunk: IgevTrunk,
    volume: V,
}

impl<V: CostVolume> IgevFront<V> {
    /// From the model root.
    pub fn load(root: &WeightPath<'_>, max_disp: usize) -> Result<Self> {
        Ok(Self {
            trunk: IgevTrunk::load(root)?,
            volume: V::load(root, max_disp)?,
        })
    }

    /// The front of [`crate::StereoModel::forward_padded`]: checks the padded pair and the
    /// iteration count, normalises both images and runs them as one batch, and `context`
    /// (the context network) on the normalised left image: after the volume, or before it
    /// and with the trunk one image at a time under a plan with
    /// [`crate::MemoryPlan::context_first`] (the same bits either way).
    ///
    /// # Shapes
    /// left, right `[1, 3, H, W]`, values 0..255, H and W multiples of 32 ->
    /// (volumes at H/4 x W/4, the context's output)
    pub fn forward_with_context<C>(
        &self,
        left: Tensor,
        right: Tensor,
        iters: usize,
        trace: &mut Trace,
        context: impl FnOnce(&Tensor, &mut Trace) -> Result<C>,
    ) -> Result<(IgevFrontOut<'_>, C)> {
        check_padded(&left, &right, iters)?;
        let x = normalize_image(left);
        if trace.plan().context_first {
            let ctx = context(&x, trace)?;
            trace.lap("context network");
            let t = self
                .trunk
                .forward_one_by_one(&x, &normalize_image(right), trace)?;
            let front = self.on_trunk(t, (!trace.enabled()).then_some(x), trace)?;
            return Ok((front, ctx));
        }
        let pair = ops::cat(&[&x, &normalize_image(right)], 0)?;
        let front = self.forward(&pair, trace)?;
        drop(pair);
        let ctx = context(&x, trace)?;
        trace.lap("context network");
        Ok((front, ctx))
    }

    /// # Shapes
    /// pair: the normalised left and right images on the batch axis `[2, 3, H, W]`
    pub fn forward(&self, pair: &Tensor, trace: &mut Trace) -> Result<IgevFrontOut<'_>> {
        let t = self.trunk.forward(pair, trace)?;
        self.on_trunk(t, None, trace)
    }

    /// The volume on the trunk's output; with `left_image` (the normalised left image)
    /// the left `stem_2x` is dropped now and recomputed from it for the upsampling.
    fn on_trunk(
        &self,
        t: TrunkOut,
        left_image: Option<Tensor>,
        trace: &mut Trace,
    ) -> Result<IgevFrontOut<'_>> {
        let stem_2x_left = match left_image {
            Some(image) => {
                drop(t.stem_2x_left);
                LeftStem::Later {
                    image,
                    stem: &self.trunk.stem_2,
                }
            }
            None => LeftStem::Held(t.stem_2x_left),
        };
        let volumes = self.volume.forward(t.feat0_pair, &t.left_feats, trace)?;
        trace.lap(V::STAGE);
        Ok(IgevFrontOut {
            volumes,
            stem_2x_left,
        })
    }
}

impl IgevFrontOut<'_> {
    /// The disparity loop of the IGEV family (IGEV-Stereo, Selective-IGEV, GREAT-IGEV,
    /// GREAT-Selective): the combined geometry sampler over the match features and the volume, `iters` updates from the
    /// initial disparity (`step(net, geo, disp, name)` returns the increment and updates
    /// `net`), and the context upsampling of the last one with the mask features of
    /// `net[0]`. Traces every tap the official code exposes. The hidden states and `step`
    /// (with what it captured: the context) are dropped before the upsampling.
    #[allow(clippy::too_many_arguments)]
    pub fn iterate(
        self,
        mut net: [Tensor; 3],
        cv_radius: usize,
        cv_levels: usize,
        iters: usize,
        upsampler: &crate::upsample::ContextUpsampler,
        mask_features: impl Fn(&Tensor) -> Result<Tensor>,
        mut step: impl FnMut(
            &mut [Tensor; 3],
            &crate::update::Lookup<'_>,
            &Tensor,
            &mut Trace,
            &str,
        ) -> Result<Tensor>,
        trace: &mut Trace,
    ) -> Result<crate::network::StereoOutput> {
        let eav = self.volumes;
        let init_disp = eav.init_disp;
        // The lean plan's sampler keeps the features and the volume as they are and
        // computes each lookup's correlations on the fly (the same bits, no pyramids).
        let sampler = if trace.plan().lean_lookups && !trace.enabled() {
            great_volume::CombinedVolumeSampler::new_lean(
                eav.match_left,
                eav.match_right,
                eav.volume,
                cv_radius,
                cv_levels,
            )?
        } else {
            let sampler = great_volume::CombinedVolumeSampler::new(
                &eav.match_left,
                &eav.match_right,
                &eav.volume,
                cv_radius,
                cv_levels,
            )?;
            // The pyramids hold the volume's copy.
            drop(eav.volume);
            sampler
        };
        if trace.enabled() {
            let (g, l) = sampler.pyramids();
            for (i, t) in g.iter().enumerate() {
                trace.put(format!("cv.global_volume_pyramid.{i}"), t);
            }
            for (i, t) in l.iter().enumerate() {
                trace.put(format!("cv.local_volume_pyramid.{i}"), t);
            }
        }
        let gru_memory = crate::update::GruLoopMemory::start(&trace.plan());
        let banded_lookups = sampler.is_lean() && !trace.enabled();
        let mut disp = init_disp.clone();
        for it in 0..iters {
            // Progress, and the caller's cancellation (Ctrl-C in Python), once per iteration.
            trace.iteration(it, iters)?;
            let name = format!("gru_iter{it}");
            // A banded finest level looks up its own rows (the lean plan: the lookup's
            // map is never whole); otherwise the whole lookup, once.
            let band_lookup = |r0: usize, r1: usize| Ok(sampler.lookup_rows(&disp, (r0, r1))?);
            let geo = if banded_lookups {
                crate::update::Lookup::Rows {
                    h: disp.dim(2)?,
                    rows: &band_lookup,
                }
            } else {
                crate::update::Lookup::Whole(sampler.lookup(&disp)?)
            };
            if it == 0 && trace.enabled() {
                let (b, _, h, w) = disp.dims4("coords")?;
                trace.put(
                    format!("{name}.coords"),
                    &Tensor::from_fn(&[b, h, w, 1], |i| (i % w) as f32),
                );
            }
            trace.put(format!("{name}.disp_in"), &disp);
            if let crate::update::Lookup::Whole(geo) = &geo {
                trace.put(format!("{name}.geo_feat"), geo);
            }
            let upd = step(&mut net, &geo, &disp, trace, &name)?;
            drop(geo);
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
        // The upsampling needs none of the loop's state: the lookups' features and volume,
        // the hidden states and (moved into `step` by the callers) the context go first.
        drop((sampler, net, step));
        trace.lap("GRU iterations");
        let up = upsampler.forward(&disp, &mask_feat, &self.stem_2x_left.get()?)?;
        trace.lap("upsampling");
        trace.put(format!("gru_iter{}.disp_up", iters - 1), &up);
        Ok(crate::network::StereoOutput {
            disparity: up,
            low_res: init_disp,
        })
    }
}
