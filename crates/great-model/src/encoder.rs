//! The RAFT-Stereo encoders: `ResidualBlock` (BatchNorm or InstanceNorm), `BasicEncoder`
//! (GREAT-RAFT's feature network `fnet`, InstanceNorm) and `MultiBasicEncoder` (the context
//! network `cnet` of all three networks, BatchNorm).

use crate::layers::{Act, Conv2d, Norm, IN_EPS};
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;

/// A conv followed by the residual block's norm: BatchNorm at `norm` folded into the conv,
/// or InstanceNorm applied after it (no parameters, so no keys).
struct NormedConv {
    conv: Conv2d,
    instance: bool,
}

impl NormedConv {
    fn load(conv: Conv2d, norm: Norm, bn: &WeightPath<'_>) -> Result<Self> {
        Ok(match norm {
            Norm::Batch => Self {
                conv: conv.fold_bn(bn)?,
                instance: false,
            },
            Norm::Instance => Self {
                conv,
                instance: true,
            },
            Norm::None => Self {
                conv,
                instance: false,
            },
        })
    }

    fn fast_winograd(self) -> Result<Self> {
        Ok(Self {
            conv: self.conv.fast_winograd()?,
            ..self
        })
    }

    fn forward(&self, x: &Tensor, act: Act) -> Result<Tensor> {
        if !self.instance {
            return self.conv.forward_act(x, act);
        }
        let mut y = self.conv.forward(x)?;
        ops::instance_norm_(&mut y, IN_EPS)?;
        act.apply_(&mut y);
        Ok(y)
    }
}

/// `ResidualBlock(cin, c, norm_fn, stride)`:
/// relu(x' + relu(norm2(conv2(relu(norm1(conv1 x)))))), x' = norm3(conv1x1(x)) when the block
/// changes stride or width. BatchNorm is folded into the convs; InstanceNorm (no affine,
/// eps 1e-5) runs after them.
pub struct ResidualBlock {
    conv1: NormedConv,
    conv2: NormedConv,
    downsample: Option<NormedConv>,
}

impl ResidualBlock {
    /// `norm` is [`Norm::Batch`] (keys `norm1`, `norm2`, `downsample.1`) or
    /// [`Norm::Instance`] (no norm keys).
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        c: usize,
        stride: usize,
        norm: Norm,
    ) -> Result<Self> {
        let conv1 = NormedConv::load(
            Conv2d::square(&vb.pp("conv1"), cin, c, 3, stride, 1, true)?,
            norm,
            &vb.pp("norm1"),
        )?;
        let conv2 = NormedConv::load(
            Conv2d::square(&vb.pp("conv2"), c, c, 3, 1, 1, true)?,
            norm,
            &vb.pp("norm2"),
        )?;
        let downsample = if stride == 1 && cin == c {
            None
        } else {
            // `norm3` and `downsample.1` are one module registered twice; the key policy
            // (crate::keys) resolves the alias, we read `downsample.1`.
            let ds = vb.pp("downsample");
            Some(NormedConv::load(
                Conv2d::square(&ds.pp(0), cin, c, 1, stride, 0, true)?,
                norm,
                &ds.pp(1),
            )?)
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }

    /// The block's 3x3 convolutions on Winograd F(4x4) where they run Winograd (stride 1):
    /// for the encoders' layer1 and layer2, the most expensive convolutions outside the
    /// update block (64 channels at every pixel, 96 at every second), whose F(4x4) error
    /// measured within the rule with margin on every golden (docs/numerics.md).
    pub fn fast_winograd(self) -> Result<Self> {
        Ok(Self {
            conv1: self.conv1.fast_winograd()?,
            conv2: self.conv2.fast_winograd()?,
            downsample: self.downsample,
        })
    }

    /// # Shapes
    /// `[N, Cin, H, W] -> [N, C, H/stride, W/stride]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // At full resolution each map is 64 x H x W: the first conv's output is dropped
        // as soon as the second has run, and the skip is added into the second's output
        // (x + y == y + x) instead of into a copy of x.
        let mut y = {
            let y1 = self.conv1.forward(x, Act::Relu)?;
            self.conv2.forward(&y1, Act::Relu)?
        };
        match &self.downsample {
            Some(d) => ops::add_relu_(&mut y, &d.forward(x, Act::None)?)?,
            None => ops::add_relu_(&mut y, x)?,
        }
        Ok(y)
    }
}

fn layer(
    vb: &WeightPath<'_>,
    cin: usize,
    c: usize,
    stride: usize,
    norm: Norm,
) -> Result<[ResidualBlock; 2]> {
    Ok([
        ResidualBlock::load(&vb.pp(0), cin, c, stride, norm)?,
        ResidualBlock::load(&vb.pp(1), c, c, 1, norm)?,
    ])
}

/// A [`layer`] on F(4x4): for layer1 and layer2 of both encoders (64 channels at full
/// resolution, 96 at half), where most of the encoders' work is; layer3 and below
/// (128 channels) keep F(2x2) (docs/numerics.md).
fn fast([a, b]: [ResidualBlock; 2]) -> Result<[ResidualBlock; 2]> {
    Ok([a.fast_winograd()?, b.fast_winograd()?])
}

fn run(blocks: &[ResidualBlock], x: &Tensor) -> Result<Tensor> {
    let mut h = blocks[0].forward(x)?;
    for b in &blocks[1..] {
        h = b.forward(&h)?;
    }
    Ok(h)
}

/// `MultiBasicEncoder(out_channels=[[128]*3, [128]*3], norm_fn="batch", downsample=2)`.
pub struct MultiBasicEncoder {
    conv1: Conv2d,
    layers: Vec<[ResidualBlock; 2]>,
    outputs04: Vec<(ResidualBlock, Conv2d)>,
    outputs08: Vec<(ResidualBlock, Conv2d)>,
    outputs16: Vec<Conv2d>,
}

impl MultiBasicEncoder {
    /// `heads` output heads (2: hidden state and context) of `c` channels per level.
    pub fn load(vb: &WeightPath<'_>, heads: usize, c: usize) -> Result<Self> {
        // downsample = 2: the 7x7 conv and layer1 stay at full resolution.
        let conv1 =
            Conv2d::square(&vb.pp("conv1"), 3, 64, 7, 1, 3, true)?.fold_bn(&vb.pp("norm1"))?;
        let bn = Norm::Batch;
        let layers = vec![
            fast(layer(&vb.pp("layer1"), 64, 64, 1, bn)?)?,
            fast(layer(&vb.pp("layer2"), 64, 96, 2, bn)?)?,
            layer(&vb.pp("layer3"), 96, 128, 2, bn)?,
            layer(&vb.pp("layer4"), 128, 128, 2, bn)?,
            layer(&vb.pp("layer5"), 128, 128, 2, bn)?,
        ];
        let head = |name: &str, i: usize| -> Result<(ResidualBlock, Conv2d)> {
            let p = vb.pp(name).pp(i);
            Ok((
                ResidualBlock::load(&p.pp(0), 128, 128, 1, bn)?,
                Conv2d::square(&p.pp(1), 128, c, 3, 1, 1, true)?,
            ))
        };
        Ok(Self {
            conv1,
            layers,
            outputs04: (0..heads)
                .map(|i| head("outputs04", i))
                .collect::<Result<_>>()?,
            outputs08: (0..heads)
                .map(|i| head("outputs08", i))
                .collect::<Result<_>>()?,
            outputs16: (0..heads)
                .map(|i| Conv2d::square(&vb.pp("outputs16").pp(i), 128, c, 3, 1, 1, true))
                .collect::<Result<_>>()?,
        })
    }

    /// # Shapes
    /// `[N, 3, H, W]` -> per level (1/4, 1/8, 1/16) a list of `heads` `[N, c, h, w]` maps
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Vec<Tensor>>> {
        let mut h = self.conv1.forward_act(x, Act::Relu)?;
        for l in &self.layers[..3] {
            h = run(l, &h)?;
        }
        let heads = |list: &[(ResidualBlock, Conv2d)], h: &Tensor| -> Result<Vec<Tensor>> {
            list.iter()
                .map(|(rb, conv)| conv.forward(&rb.forward(h)?))
                .collect()
        };
        let o04 = heads(&self.outputs04, &h)?;
        h = run(&self.layers[3], &h)?;
        let o08 = heads(&self.outputs08, &h)?;
        h = run(&self.layers[4], &h)?;
        let o16 = self
            .outputs16
            .iter()
            .map(|c| c.forward(&h))
            .collect::<Result<_>>()?;
        Ok(vec![o04, o08, o16])
    }
}

/// `BasicEncoder(out_channels, norm_fn="instance", downsample=2)`, GREAT-RAFT's feature
/// network: a 7x7 conv and layer1 at full resolution, layer2 and layer3 each halving, and
/// a 1x1 output conv (no norm keys anywhere: InstanceNorm has no parameters).
pub struct BasicEncoder {
    conv1: NormedConv,
    layers: [[ResidualBlock; 2]; 3],
    conv2: Conv2d,
}

impl BasicEncoder {
    /// `norm` of every block (GREAT-RAFT: [`Norm::Instance`]), `out` output channels.
    pub fn load(vb: &WeightPath<'_>, out: usize, norm: Norm) -> Result<Self> {
        if norm == Norm::None {
            return Err(ModelError::Input(
                "BasicEncoder: norm_fn \"none\" is not used by GREAT-Stereo".into(),
            ));
        }
        // downsample = 2: conv1 stride 1 + (2 > 2) = 1, layer2 1 + (2 > 1) = 2, layer3 2.
        let conv1 = NormedConv::load(
            Conv2d::square(&vb.pp("conv1"), 3, 64, 7, 1, 3, true)?,
            norm,
            &vb.pp("norm1"),
        )?;
        Ok(Self {
            conv1,
            layers: [
                fast(layer(&vb.pp("layer1"), 64, 64, 1, norm)?)?,
                fast(layer(&vb.pp("layer2"), 64, 96, 2, norm)?)?,
                layer(&vb.pp("layer3"), 96, 128, 2, norm)?,
            ],
            conv2: Conv2d::square(&vb.pp("conv2"), 128, out, 1, 1, 0, true)?,
        })
    }

    /// # Shapes
    /// `[N, 3, H, W] -> [N, out, H/4, W/4]`. Every op is per sample (InstanceNorm included),
    /// so a caller may run images one at a time to bound memory.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.conv1.forward(x, Act::Relu)?;
        for l in &self.layers {
            h = run(l, &h)?;
        }
        self.conv2.forward(&h)
    }
}
