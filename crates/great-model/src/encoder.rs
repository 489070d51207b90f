//! `MultiBasicEncoder` (RAFT-Stereo's context network) with BatchNorm, as GREAT-IGEV's `cnet`.

use crate::layers::{Act, Conv2d};
use crate::Result;
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;

/// `ResidualBlock` with BatchNorm (folded): relu(x' + relu(bn2(conv2(relu(bn1(conv1 x)))))),
/// x' = bn3(conv1x1(x)) when the block changes stride or width.
pub struct ResidualBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    downsample: Option<Conv2d>,
}

impl ResidualBlock {
    pub fn load(vb: &WeightPath<'_>, cin: usize, c: usize, stride: usize) -> Result<Self> {
        let conv1 = Conv2d::square(&vb.pp("conv1"), cin, c, 3, stride, 1, true)?
            .fold_bn(&vb.pp("norm1"))?;
        let conv2 =
            Conv2d::square(&vb.pp("conv2"), c, c, 3, 1, 1, true)?.fold_bn(&vb.pp("norm2"))?;
        let downsample = if stride == 1 && cin == c {
            None
        } else {
            // `norm3` and `downsample.1` are one module registered twice; the importer
            // resolves the alias, we read `downsample.1`.
            let ds = vb.pp("downsample");
            Some(Conv2d::square(&ds.pp(0), cin, c, 1, stride, 0, true)?.fold_bn(&ds.pp(1))?)
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }

    /// # Shapes
    /// `[N, Cin, H, W] -> [N, C, H/stride, W/stride]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // At full resolution each map is 64 x H x W: the first conv's output is dropped
        // as soon as the second has run, and the skip is added into the second's output
        // (x + y == y + x) instead of into a copy of x.
        let mut y = {
            let y1 = self.conv1.forward_act(x, Act::Relu)?;
            self.conv2.forward_act(&y1, Act::Relu)?
        };
        match &self.downsample {
            Some(d) => ops::add_(&mut y, &d.forward(x)?)?,
            None => ops::add_(&mut y, x)?,
        }
        ops::relu_(&mut y);
        Ok(y)
    }
}

fn layer(vb: &WeightPath<'_>, cin: usize, c: usize, stride: usize) -> Result<[ResidualBlock; 2]> {
    Ok([
        ResidualBlock::load(&vb.pp(0), cin, c, stride)?,
        ResidualBlock::load(&vb.pp(1), c, c, 1)?,
    ])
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
        let layers = vec![
            layer(&vb.pp("layer1"), 64, 64, 1)?,
            layer(&vb.pp("layer2"), 64, 96, 2)?,
            layer(&vb.pp("layer3"), 96, 128, 2)?,
            layer(&vb.pp("layer4"), 128, 128, 2)?,
            layer(&vb.pp("layer5"), 128, 128, 2)?,
        ];
        let head = |name: &str, i: usize| -> Result<(ResidualBlock, Conv2d)> {
            let p = vb.pp(name).pp(i);
            Ok((
                ResidualBlock::load(&p.pp(0), 128, 128, 1)?,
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
