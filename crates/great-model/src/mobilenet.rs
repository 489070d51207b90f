//! `Mobilenetv2Encoder`: timm's mobilenetv2_100 trunk (features_only) cut into five stages,
//! then three Conv2xIN deconvolutions back to 1/4 resolution.

use crate::layers::{Act, BasicConv, Conv2d, Conv2x, Norm};
use crate::trace::Trace;
use crate::Result;
use great_kernels::Conv2dParams;
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;

/// One timm block: depthwise-separable (expansion 0 marks it) or inverted residual.
struct MbBlock {
    conv_pw: Option<Conv2d>,
    conv_dw: Conv2d,
    conv_pwl: Conv2d,
    residual: bool,
}

impl MbBlock {
    /// Depthwise-separable block: conv_dw, bn1, ReLU6, conv_pw, bn2 (no act).
    fn depthwise_separable(vb: &WeightPath<'_>, cin: usize, cout: usize) -> Result<Self> {
        let conv_dw = Conv2d::load(
            &vb.pp("conv_dw"),
            cin,
            cin,
            (3, 3),
            Conv2dParams::new(1, 1).groups(cin),
            false,
        )?
        .fold_bn(&vb.pp("bn1"))?;
        let conv_pwl =
            Conv2d::square(&vb.pp("conv_pw"), cin, cout, 1, 1, 0, false)?.fold_bn(&vb.pp("bn2"))?;
        Ok(Self {
            conv_pw: None,
            conv_dw,
            conv_pwl,
            residual: false,
        })
    }

    /// Inverted residual: conv_pw (expand), bn1, ReLU6, conv_dw (stride), bn2, ReLU6,
    /// conv_pwl, bn3, + input when stride 1 and cin == cout.
    fn inverted_residual(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        stride: usize,
        expansion: usize,
    ) -> Result<Self> {
        let mid = cin * expansion;
        let conv_pw =
            Conv2d::square(&vb.pp("conv_pw"), cin, mid, 1, 1, 0, false)?.fold_bn(&vb.pp("bn1"))?;
        let conv_dw = Conv2d::load(
            &vb.pp("conv_dw"),
            mid,
            mid,
            (3, 3),
            Conv2dParams::new(stride, 1).groups(mid),
            false,
        )?
        .fold_bn(&vb.pp("bn2"))?;
        let conv_pwl = Conv2d::square(&vb.pp("conv_pwl"), mid, cout, 1, 1, 0, false)?
            .fold_bn(&vb.pp("bn3"))?;
        Ok(Self {
            conv_pw: Some(conv_pw),
            conv_dw,
            conv_pwl,
            residual: stride == 1 && cin == cout,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The depthwise-separable block reads its input as it is (a copy of the 2 x 32
        // x H/2 x W/2 map had cost 3-8 ms at 384x1248).
        let expanded = match &self.conv_pw {
            Some(pw) => Some(pw.forward_act(x, Act::Relu6)?),
            None => None,
        };
        let h = self
            .conv_dw
            .forward_act(expanded.as_ref().unwrap_or(x), Act::Relu6)?;
        drop(expanded);
        let mut y = self.conv_pwl.forward(&h)?;
        if self.residual {
            ops::add_(&mut y, x)?;
        }
        Ok(y)
    }
}

/// (blocks, out channels, first stride) of timm mobilenetv2_100 stages 1..=5 (all inverted
/// residuals with expansion 6); stage 0 is the depthwise-separable block, stage 6 is unused.
const STAGES: [(usize, usize, usize); 5] =
    [(2, 24, 2), (3, 32, 2), (4, 64, 2), (3, 96, 1), (3, 160, 2)];

pub struct Mobilenetv2Encoder {
    conv_stem: Conv2d,
    /// block0 .. block4, each a list of timm blocks.
    blocks: Vec<Vec<MbBlock>>,
    deconv32_16: Conv2x,
    deconv16_8: Conv2x,
    deconv8_4: Conv2x,
    conv4: BasicConv,
}

impl Mobilenetv2Encoder {
    pub fn load(vb: &WeightPath<'_>) -> Result<Self> {
        let conv_stem =
            Conv2d::square(&vb.pp("conv_stem"), 3, 32, 3, 2, 1, false)?.fold_bn(&vb.pp("bn1"))?;
        let mut blocks = vec![vec![MbBlock::depthwise_separable(
            &vb.pp("block0").pp(0).pp(0),
            32,
            16,
        )?]];
        // block1 = stage 1, block2 = stage 2, block3 = stages 3 and 4, block4 = stage 5.
        let groups: [&[usize]; 4] = [&[0], &[1], &[2, 3], &[4]];
        let mut cin = 16;
        for (g, stages) in groups.iter().enumerate() {
            let bvb = vb.pp(format!("block{}", g + 1));
            let mut list = Vec::new();
            for (si, &stage) in stages.iter().enumerate() {
                let (n, cout, stride) = STAGES[stage];
                for i in 0..n {
                    list.push(MbBlock::inverted_residual(
                        &bvb.pp(si).pp(i),
                        cin,
                        cout,
                        if i == 0 { stride } else { 1 },
                        6,
                    )?);
                    cin = cout;
                }
            }
            blocks.push(list);
        }
        Ok(Self {
            conv_stem,
            blocks,
            deconv32_16: Conv2x::load(&vb.pp("deconv32_16"), 160, 96, Norm::Instance)?,
            deconv16_8: Conv2x::load(&vb.pp("deconv16_8"), 192, 32, Norm::Instance)?,
            deconv8_4: Conv2x::load(&vb.pp("deconv8_4"), 64, 24, Norm::Instance)?,
            conv4: BasicConv::in2d(&vb.pp("conv4"), 48, 48, 3, 1, 1)?,
        })
    }

    /// # Shapes
    /// `[N, 3, H, W]` (normalised to [-1, 1]) -> `[[N,48,H/4,W/4], [N,64,H/8,W/8],
    /// [N,192,H/16,W/16], [N,160,H/32,W/32]]`
    pub fn forward(&self, x: &Tensor, _trace: &mut Trace) -> Result<Vec<Tensor>> {
        let mut outs: Vec<Tensor> = Vec::with_capacity(4);
        // The map the next stage starts from, while it is not a pyramid level in `outs`
        // (whose last element it then reads in place instead of a copy).
        let mut held = Some(self.conv_stem.forward_act(x, Act::Relu6)?);
        for (i, stage) in self.blocks.iter().enumerate() {
            let (first, rest) = stage.split_first().ok_or_else(|| {
                crate::ModelError::Input("MobileNetV2: a stage without blocks".into())
            })?;
            let input = held.as_ref().or(outs.last()).ok_or_else(|| {
                crate::ModelError::Input("MobileNetV2: no input to a stage".into())
            })?;
            let mut h = first.forward(input)?;
            for b in rest {
                h = b.forward(&h)?;
            }
            // The first stage's output (1/2 resolution) is not a pyramid level.
            if i > 0 {
                outs.push(h);
                held = None;
            } else {
                held = Some(h);
            }
        }
        drop(held);
        let [o4, o8, o16, o32]: [Tensor; 4] = outs
            .try_into()
            .map_err(|_| crate::ModelError::Input("MobileNetV2: five stages expected".into()))?;
        let o16 = self.deconv32_16.forward(&o32, &o16)?;
        let o8 = self.deconv16_8.forward(&o16, &o8)?;
        let o4 = self.deconv8_4.forward(&o8, &o4)?;
        let o4 = self.conv4.forward(&o4)?;
        Ok(vec![o4, o8, o16, o32])
    }
}
