//! The update block of GREAT-IGEV: motion encoder, three ConvGRUs (1/4, 1/8, 1/16) and
//! the disparity and mask heads (`BasicMultiUpdateBlock`).

use crate::layers::{Act, Conv2d};
use crate::trace::Trace;
use crate::Result;
use great_tensor::ops::{self, Pool2d};
use great_tensor::Tensor;
use great_volume::{gru_combine, gru_gates};
use great_weights::WeightPath;

/// `pool2x`: avg_pool2d(3, stride 2, padding 1), count_include_pad.
pub fn pool2x(x: &Tensor) -> Result<Tensor> {
    Ok(ops::avg_pool2d(x, Pool2d::square(3, 2, 1))?)
}

/// `interp`: bilinear, align_corners=True, to `like`'s size.
pub fn interp(x: &Tensor, like: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = like.dims4("interp")?;
    Ok(ops::interpolate_bilinear_ac(x, h, w)?)
}

/// `ConvGRU(c, cin)`, 3x3 gates, with context biases cz, cr, cq.
pub struct ConvGru {
    /// convz and convr stacked: both read the same [h, x].
    convzr: Conv2d,
    convq: Conv2d,
}

impl ConvGru {
    pub fn load(vb: &WeightPath<'_>, c: usize, cin: usize) -> Result<Self> {
        let conv = |n: &str| Conv2d::square(&vb.pp(n), c + cin, c, 3, 1, 1, true)?.fast_winograd();
        Ok(Self {
            convzr: Conv2d::stacked(&conv("convz")?, &conv("convr")?)?,
            convq: conv("convq")?,
        })
    }

    /// # Shapes
    /// h `[N, c, H, W]`, ctx = [cz, cr, cq] each `[N, c, H, W]`, inputs concatenated on
    /// channels to `cin` -> new h
    pub fn forward(&self, h: &Tensor, ctx: &[Tensor], inputs: &[&Tensor]) -> Result<Tensor> {
        // [h, x] and [r * h, x] are fed as channel blocks: the convolutions read them
        // in place instead of from concatenated copies.
        let hx: Vec<&Tensor> = std::iter::once(h).chain(inputs.iter().copied()).collect();
        let mut zr = self.convzr.forward_cat(&hx)?;
        let rh = gru_gates(&mut zr, &ctx[0], &ctx[1], h)?;
        let rhx: Vec<&Tensor> = std::iter::once(&rh).chain(inputs.iter().copied()).collect();
        let q = self.convq.forward_cat(&rhx)?;
        let mut out = h.clone();
        gru_combine(&mut out, &zr, &q, &ctx[2])?;
        Ok(out)
    }
}

/// `BasicMotionEncoder`: lookup features and disparity -> 128 motion channels (127 + disp).
pub struct BasicMotionEncoder {
    convc1: Conv2d,
    convc2: Conv2d,
    convd1: Conv2d,
    convd2: Conv2d,
    conv: Conv2d,
}

impl BasicMotionEncoder {
    pub fn load(vb: &WeightPath<'_>, cv_channels: usize) -> Result<Self> {
        Ok(Self {
            convc1: Conv2d::square(&vb.pp("convc1"), cv_channels, 64, 1, 1, 0, true)?,
            convc2: Conv2d::square(&vb.pp("convc2"), 64, 64, 3, 1, 1, true)?.fast_winograd()?,
            convd1: Conv2d::square(&vb.pp("convd1"), 1, 64, 7, 1, 3, true)?,
            convd2: Conv2d::square(&vb.pp("convd2"), 64, 64, 3, 1, 1, true)?.fast_winograd()?,
            conv: Conv2d::square(&vb.pp("conv"), 128, 127, 3, 1, 1, true)?.fast_winograd()?,
        })
    }

    /// # Shapes
    /// disp `[N, 1, H, W]`, cv `[N, 162, H, W]` -> `[N, 128, H, W]`
    pub fn forward(&self, disp: &Tensor, cv: &Tensor) -> Result<Tensor> {
        Ok(ops::cat(&[&self.features(disp, cv)?, disp], 1)?)
    }

    /// The 127 channels before `disp` is appended: the caller passes (these, disp) as
    /// channel blocks to the GRU instead of concatenating them.
    pub fn features(&self, disp: &Tensor, cv: &Tensor) -> Result<Tensor> {
        let c = self.convc1.forward_act(cv, Act::Relu)?;
        let c = self.convc2.forward_act(&c, Act::Relu)?;
        let d = self.convd1.forward_act(disp, Act::Relu)?;
        let d = self.convd2.forward_act(&d, Act::Relu)?;
        let mut o = self.conv.forward_cat(&[&c, &d])?;
        Act::Relu.apply_(&mut o);
        Ok(o)
    }
}

/// `BasicMultiUpdateBlock` with n_gru_layers = 3, IGEV variant (mask_feat_4 returned as is).
pub struct BasicMultiUpdateBlock {
    encoder: BasicMotionEncoder,
    gru04: ConvGru,
    gru08: ConvGru,
    gru16: ConvGru,
    disp_head1: Conv2d,
    disp_head2: Conv2d,
    mask_feat_4: Conv2d,
}

impl BasicMultiUpdateBlock {
    pub fn load(vb: &WeightPath<'_>, c: usize, cv_channels: usize) -> Result<Self> {
        Ok(Self {
            encoder: BasicMotionEncoder::load(&vb.pp("encoder"), cv_channels)?,
            gru04: ConvGru::load(&vb.pp("gru04"), c, 128 + c)?,
            gru08: ConvGru::load(&vb.pp("gru08"), c, 2 * c)?,
            gru16: ConvGru::load(&vb.pp("gru16"), c, c)?,
            disp_head1: Conv2d::square(&vb.pp("disp_head").pp("conv1"), c, 256, 3, 1, 1, true)?
                .fast_winograd()?,
            disp_head2: Conv2d::square(&vb.pp("disp_head").pp("conv2"), 256, 1, 3, 1, 1, true)?,
            mask_feat_4: Conv2d::square(&vb.pp("mask_feat_4").pp(0), c, 32, 3, 1, 1, true)?,
        })
    }

    /// The mask features for context upsampling. In test mode only the last iteration's
    /// are used, so they are computed once from the final hidden state instead of every
    /// iteration (same values: they depend on net[0] alone).
    pub fn mask_features(&self, net04: &Tensor) -> Result<Tensor> {
        self.mask_feat_4.forward_act(net04, Act::Relu)
    }

    /// One iteration: gru16, gru08, motion encoder + gru04, disparity head; returns the
    /// disparity update. `net` is updated in place.
    pub fn forward(
        &self,
        net: &mut [Tensor; 3],
        inp: &[Vec<Tensor>],
        cv: &Tensor,
        disp: &Tensor,
        trace: &mut Trace,
        name: &str,
    ) -> Result<Tensor> {
        net[2] = self.gru16.forward(&net[2], &inp[2], &[&pool2x(&net[1])?])?;
        net[1] = self.gru08.forward(
            &net[1],
            &inp[1],
            &[&pool2x(&net[0])?, &interp(&net[2], &net[1])?],
        )?;
        // motion features = cat(features, disp), fed to gru04 as two channel blocks.
        let motion = self.encoder.features(disp, cv)?;
        trace.put_with(format!("{name}.motion_features"), || {
            ops::cat(&[&motion, disp], 1).ok()
        });
        net[0] = self.gru04.forward(
            &net[0],
            &inp[0],
            &[&motion, disp, &interp(&net[1], &net[0])?],
        )?;
        let delta = self
            .disp_head2
            .forward(&self.disp_head1.forward_act(&net[0], Act::Relu)?)?;
        Ok(delta)
    }
}
