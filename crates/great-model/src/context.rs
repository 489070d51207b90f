//! The context network of the left image and what the update blocks make of it: the initial
//! hidden states `tanh(cnet[i][0])` and per-level context, either through
//! `context_zqr_convs` into the ConvGRU biases (cz, cr, cq; GREAT-IGEV, GREAT-RAFT,
//! RAFT-Stereo) or
//! channel-attended with a spatial attention map (GREAT-Selective's `cam` and `sam`).

use crate::encoder::{MultiBasicEncoder, MultiEncoderSpec};
use crate::layers::Conv2d;
use crate::refiners::{ChannelAttention, SpatialAttention};
use crate::trace::Trace;
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use great_weights::WeightPath;

/// The three levels of a context network's output as an array (GREAT-Stereo has three).
pub(crate) fn three(v: Vec<Tensor>) -> Result<[Tensor; 3]> {
    v.try_into()
        .map_err(|_| ModelError::Input("the context network has three levels".into()))
}

/// `cnet` + `context_zqr_convs`.
pub struct ZqrContext {
    cnet: MultiBasicEncoder,
    context_zqr_convs: Vec<Conv2d>,
}

/// Hidden states and ConvGRU context biases per level (finest first: 1/4, 1/8, 1/16 with
/// n_downsample 2).
pub struct ZqrContextOut {
    pub net: Vec<Tensor>,
    /// Per level `[cz, cr, cq]`.
    pub inp: Vec<Vec<Tensor>>,
}

impl ZqrContext {
    /// From the model root, `c` channels per level (hidden = context = 128): GREAT-Stereo's
    /// context network.
    pub fn load(root: &WeightPath<'_>, c: usize) -> Result<Self> {
        Self::load_spec(root, &MultiEncoderSpec::great(c))
    }

    /// From the model root, `cnet` built as `spec` says, one `context_zqr_convs` conv per
    /// level.
    pub fn load_spec(root: &WeightPath<'_>, spec: &MultiEncoderSpec) -> Result<Self> {
        if spec.heads != 2 {
            return Err(ModelError::Input(format!(
                "the context network needs 2 heads per level (hidden, context), not {}",
                spec.heads
            )));
        }
        let c = spec.channels;
        Ok(Self {
            cnet: MultiBasicEncoder::load_spec(&root.pp("cnet"), spec)?,
            context_zqr_convs: (0..spec.levels)
                .map(|i| {
                    Conv2d::square(&root.pp("context_zqr_convs").pp(i), c, 3 * c, 3, 1, 1, true)
                })
                .collect::<Result<_>>()?,
        })
    }

    /// The context network (for its trunk alone: RAFT-Stereo's shared backbone).
    pub fn cnet(&self) -> &MultiBasicEncoder {
        &self.cnet
    }

    /// # Shapes
    /// the normalised left image `[1, 3, H, W]`
    pub fn forward(&self, left: &Tensor, trace: &mut Trace) -> Result<ZqrContextOut> {
        let trunk = self.cnet.trunk_planned(left, &trace.plan())?;
        let heads = self.cnet.heads(&trunk)?;
        drop(trunk);
        self.outputs_of_heads(heads, trace)
    }

    /// [`ZqrContext::forward`] from the output of the context network's trunk
    /// ([`MultiBasicEncoder::trunk`]).
    ///
    /// # Shapes
    /// `[1, 128, h, w]` (the left image's trunk output)
    pub fn from_trunk(&self, trunk: &Tensor, trace: &mut Trace) -> Result<ZqrContextOut> {
        self.outputs_of_heads(self.cnet.heads(trunk)?, trace)
    }

    /// The hidden states and context biases from the heads' maps, which it consumes: tanh
    /// and ReLU in place. Under the lean plan each `context_zqr_convs` conv is run as its
    /// three output blocks (z, r, q: each channel the same dot products, so the same
    /// bits) instead of once and split, which held the 3c-channel map and its three
    /// copies at once.
    fn outputs_of_heads(
        &self,
        heads: Vec<Vec<Tensor>>,
        trace: &mut Trace,
    ) -> Result<ZqrContextOut> {
        let lean = trace.plan().is_lean() && !trace.enabled();
        let mut net = Vec::with_capacity(heads.len());
        let mut inp = Vec::with_capacity(heads.len());
        for (i, (level, conv)) in heads.into_iter().zip(&self.context_zqr_convs).enumerate() {
            let [mut h, mut c]: [Tensor; 2] = level.try_into().map_err(|_| {
                ModelError::Input("the context network needs 2 heads per level".into())
            })?;
            trace.put(format!("cnet.{i}.0"), &h);
            trace.put(format!("cnet.{i}.1"), &c);
            ops::tanh_(&mut h);
            net.push(h);
            ops::relu_(&mut c);
            if lean {
                let part = conv.out_channels() / 3;
                inp.push(
                    (0..3)
                        .map(|k| conv.output_channels(k * part, part)?.forward(&c))
                        .collect::<Result<Vec<_>>>()?,
                );
                continue;
            }
            let z = conv.forward(&c)?;
            drop(c);
            trace.put(format!("context_zqr_convs.{i}"), &z);
            inp.push(ops::chunk(&z, 3, 1)?);
        }
        Ok(ZqrContextOut { net, inp })
    }
}

/// `cnet` + `cam` (`ChannelAttentionEnhancement(128)`) + `sam` (`SpatialAttentionExtractor`).
pub struct SelectiveContext {
    cnet: MultiBasicEncoder,
    cam: ChannelAttention,
    sam: SpatialAttention,
}

/// Hidden states, context and its spatial attention per level (1/4, 1/8, 1/16).
pub struct SelectiveContextOut {
    pub net: [Tensor; 3],
    /// `cam(x) * x`, x = relu(cnet[i][1]).
    pub inp: [Tensor; 3],
    /// `sam(inp[i])` `[1, 1, h, w]`.
    pub attn: [Tensor; 3],
}

impl SelectiveContext {
    pub fn load(root: &WeightPath<'_>, c: usize) -> Result<Self> {
        Ok(Self {
            cnet: MultiBasicEncoder::load(&root.pp("cnet"), 2, c)?,
            cam: ChannelAttention::enhancement(&root.pp("cam"), c)?,
            sam: SpatialAttention::load(&root.pp("sam").pp("samconv"))?,
        })
    }

    /// The context path of one level: `inp = cam(x) * x`, `attn = sam(inp)`.
    ///
    /// # Shapes
    /// x = relu(context head) `[N, C, h, w]` -> (`[N, C, h, w]`, `[N, 1, h, w]`)
    pub fn attend(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut inp = x.clone();
        let a = self.cam.forward(x)?;
        ops::mul_(&mut inp, &a)?;
        let attn = self.sam.forward(&inp)?;
        Ok((inp, attn))
    }

    /// # Shapes
    /// the normalised left image `[1, 3, H, W]`
    pub fn forward(&self, left: &Tensor, trace: &mut Trace) -> Result<SelectiveContextOut> {
        let trunk = self.cnet.trunk_planned(left, &trace.plan())?;
        let cnet = self.cnet.heads(&trunk)?;
        drop(trunk);
        let (mut net, mut inp, mut attn) = (Vec::new(), Vec::new(), Vec::new());
        for (i, level) in cnet.iter().enumerate() {
            trace.put(format!("cnet.{i}.0"), &level[0]);
            trace.put(format!("cnet.{i}.1"), &level[1]);
            net.push(ops::tanh(&level[0]));
            trace.put_with(format!("cam.{i}"), || {
                self.cam.forward(&ops::relu(&level[1])).ok()
            });
            let (x, s) = self.attend(&ops::relu(&level[1]))?;
            trace.put(format!("inp.{i}"), &x);
            trace.put(format!("sam.{i}"), &s);
            inp.push(x);
            attn.push(s);
        }
        Ok(SelectiveContextOut {
            net: three(net)?,
            inp: three(inp)?,
            attn: three(attn)?,
        })
    }
}
