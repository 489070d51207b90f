//! Building blocks shared by the networks: convolutions with optional folded BatchNorm,
//! the `BasicConv` / `BasicConvIN` / `Conv2x` family, LayerNorm and Linear.
//!
//! Each layer is a struct built from a [`WeightPath`] that walks the checkpoint key path
//! (`vb.pp("conv")` ~ `<prefix>.conv.weight`), with a `forward`. BatchNorm (eval) is
//! folded into the preceding convolution once, at load.

use crate::bands::{BandRows, RowConv};
use crate::Result;
use great_kernels::{Conv2dParams, Conv3dParams, PreparedConv2d, WinogradTile};
use great_tensor::ops;
use great_tensor::Tensor;
use great_weights::{fold_batchnorm, fold_batchnorm_transposed, WeightPath};

/// BatchNorm eps used everywhere in GREAT-Stereo (PyTorch default).
pub const BN_EPS: f32 = 1e-5;
/// InstanceNorm eps (PyTorch default).
pub const IN_EPS: f32 = 1e-5;

/// Post-conv activation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Act {
    None,
    Relu,
    Relu6,
    /// LeakyReLU(0.01), the activation of every BasicConv / BasicConvIN.
    Leaky,
    Silu,
    Sigmoid,
    Tanh,
}

impl Act {
    pub fn apply_(self, x: &mut Tensor) {
        match self {
            Act::None => {}
            Act::Relu => ops::relu_(x),
            Act::Relu6 => ops::relu6_(x),
            Act::Leaky => ops::leaky_relu_(x, ops::LEAKY_SLOPE),
            // Vectorised (great_kernels::vmath: within 2.5 ulp of float64, as libm's).
            Act::Silu => par_slices(x, great_kernels::vmath::silu_),
            Act::Sigmoid => par_slices(x, |s| great_kernels::vmath::sigmoid_add_(s, None)),
            Act::Tanh => ops::tanh_(x),
        }
    }
}

/// InstanceNorm (no affine parameters, [`IN_EPS`]) then `act`; an activation that is a
/// plain function of each value runs in the norm's own pass over the map (the same bits as
/// the two passes, one read and write of the map fewer).
pub fn instance_norm_act_(y: &mut Tensor, act: Act) -> Result<()> {
    match act {
        Act::None => ops::instance_norm_(y, IN_EPS)?,
        Act::Relu => ops::instance_norm_map_(y, IN_EPS, ops::relu_f)?,
        Act::Relu6 => ops::instance_norm_map_(y, IN_EPS, ops::relu6_f)?,
        Act::Leaky => {
            ops::instance_norm_map_(y, IN_EPS, |v| ops::leaky_relu_f(v, ops::LEAKY_SLOPE))?
        }
        Act::Silu | Act::Sigmoid | Act::Tanh => {
            ops::instance_norm_(y, IN_EPS)?;
            act.apply_(y);
        }
    }
    Ok(())
}

/// `f` on pieces of `x` in parallel.
fn par_slices(x: &mut Tensor, f: impl Fn(&mut [f32]) + Sync + Send) {
    use rayon::prelude::*;
    x.data_mut().par_chunks_mut(1 << 14).for_each(f);
}

fn vec_of(t: Tensor) -> Vec<f32> {
    t.into_data()
}

fn load_bn(vb: &WeightPath<'_>, c: usize) -> Result<[Vec<f32>; 4]> {
    Ok([
        vec_of(vb.get("weight", &[c])?),
        vec_of(vb.get("bias", &[c])?),
        vec_of(vb.get("running_mean", &[c])?),
        vec_of(vb.get("running_var", &[c])?),
    ])
}

/// A 2-D convolution (`nn.Conv2d`), possibly with a BatchNorm folded in.
#[derive(Debug, Clone)]
pub struct Conv2d {
    /// Weights (BatchNorm folded) prepared once for the kernel strategy that runs them.
    conv: PreparedConv2d,
}

impl Conv2d {
    fn new(weight: Tensor, bias: Option<Vec<f32>>, params: Conv2dParams) -> Result<Self> {
        Ok(Self {
            conv: PreparedConv2d::new(weight, bias, params)?,
        })
    }

    fn with_tile(
        weight: Tensor,
        bias: Option<Vec<f32>>,
        params: Conv2dParams,
        tile: WinogradTile,
    ) -> Result<Self> {
        Ok(Self {
            conv: PreparedConv2d::with_winograd_tile(weight, bias, params, tile)?,
        })
    }

    /// Loads `<vb>.weight` [out, in/groups, kh, kw] and, with `bias`, `<vb>.bias`.
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        k: (usize, usize),
        params: Conv2dParams,
        bias: bool,
    ) -> Result<Self> {
        let weight = vb.get("weight", &[cout, cin / params.groups, k.0, k.1])?;
        let bias = if bias {
            Some(vec_of(vb.get("bias", &[cout])?))
        } else {
            None
        };
        Self::new(weight, bias, params)
    }

    /// Square kernel `k`, stride `s`, padding `p`.
    pub fn square(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        k: usize,
        s: usize,
        p: usize,
        bias: bool,
    ) -> Result<Self> {
        Self::load(vb, cin, cout, (k, k), Conv2dParams::new(s, p), bias)
    }

    /// The same layer on the larger Winograd tile `tile` (F(4x4, 3x3) or F(6x6, 3x3), when
    /// it runs on the Winograd path): 1.78x and 2.25x fewer multiplies than F(2x2), about
    /// 10x and 20-30x its rounding. For the update block's layers, whose error the
    /// iterations do not amplify; the feature and context networks' errors are amplified
    /// by the attention and the cost volume, so they keep F(2x2) (measured:
    /// docs/numerics.md). F(6x6) runs at the AVX-512 level only (F(4x4) below it, see
    /// [`WinogradTile::running_at`]).
    pub fn fast_winograd(self, tile: WinogradTile) -> Result<Self> {
        let conv = PreparedConv2d::with_winograd_tile(
            self.weight().clone(),
            self.bias().map(<[f32]>::to_vec),
            *self.conv.params(),
            tile,
        )?;
        Ok(Self { conv })
    }

    fn tile(&self) -> WinogradTile {
        self.conv.winograd_tile().unwrap_or(WinogradTile::F2)
    }

    /// Folds the eval-mode BatchNorm at `bn` into this conv.
    pub fn fold_bn(self, bn: &WeightPath<'_>) -> Result<Self> {
        let c = self.weight().shape()[0];
        let [g, b, m, v] = load_bn(bn, c)?;
        let (weight, bias) = fold_batchnorm(self.weight(), self.bias(), &g, &b, &m, &v, BN_EPS)?;
        Self::with_tile(weight, Some(bias), *self.conv.params(), self.tile())
    }

    pub fn out_channels(&self) -> usize {
        self.weight().shape()[0]
    }

    /// Two convolutions of the same input as one, output channels of `a` first. Each
    /// output channel is the same dot product as before; the input is read (and for
    /// im2col / Winograd, transformed) once instead of twice.
    pub fn stacked(a: &Conv2d, b: &Conv2d) -> Result<Conv2d> {
        if a.conv.params() != b.conv.params()
            || a.weight().shape()[1..] != b.weight().shape()[1..]
            || a.bias().is_some() != b.bias().is_some()
        {
            return Err(crate::ModelError::Input(format!(
                "cannot stack convolutions {:?} and {:?}",
                a.weight().shape(),
                b.weight().shape()
            )));
        }
        let weight = ops::cat(&[a.weight(), b.weight()], 0)?;
        let bias = match (a.bias(), b.bias()) {
            (Some(x), Some(y)) => Some([x, y].concat()),
            _ => None,
        };
        Self::with_tile(weight, bias, *a.conv.params(), a.tile())
    }

    /// Splits the input channels `at .. at + len` off: returns (this conv on the other
    /// channels, without bias; this conv on those channels only, with the bias), whose
    /// outputs sum to this conv's. For an input that is the same on every call (a GRU's
    /// context map), the second runs once and its output joins the first's as a bias map.
    pub fn split_inputs(&self, at: usize, len: usize) -> Result<(Conv2d, Conv2d)> {
        let w = self.weight();
        let cin = w.shape()[1];
        if self.conv.params().groups != 1 || at + len > cin || len == 0 || len == cin {
            return Err(crate::ModelError::Input(format!(
                "cannot split input channels {at}..{} off a convolution of {:?}",
                at + len,
                w.shape()
            )));
        }
        let before = ops::narrow(w, 1, 0, at)?;
        let after = ops::narrow(w, 1, at + len, cin - at - len)?;
        let rest = ops::cat(&[&before, &after], 1)?;
        let part = ops::narrow(w, 1, at, len)?;
        let params = *self.conv.params();
        Ok((
            Self::with_tile(rest, None, params, self.tile())?,
            Self::with_tile(part, self.bias().map(<[f32]>::to_vec), params, self.tile())?,
        ))
    }

    /// This conv's output channels `at .. at + len` alone (each is the same dot product
    /// as in the whole layer, so the same bits where the kernel computes channels
    /// independently, as the 2-D paths do).
    pub fn output_channels(&self, at: usize, len: usize) -> Result<Conv2d> {
        let w = self.weight();
        let cout = w.shape()[0];
        if self.conv.params().groups != 1 || at + len > cout || len == 0 {
            return Err(crate::ModelError::Input(format!(
                "cannot take output channels {at}..{} of a convolution of {:?}",
                at + len,
                w.shape()
            )));
        }
        let weight = ops::narrow(w, 0, at, len)?;
        let bias = self.bias().map(|b| b[at..at + len].to_vec());
        Self::with_tile(weight, bias, *self.conv.params(), self.tile())
    }

    pub fn weight(&self) -> &Tensor {
        self.conv.weight()
    }

    pub fn bias(&self) -> Option<&[f32]> {
        self.conv.bias()
    }

    /// The layer as the kernels run it.
    pub fn prepared(&self) -> &PreparedConv2d {
        &self.conv
    }

    /// # Shapes
    /// `[N, Cin, H, W] -> [N, Cout, H', W']`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.conv.forward(x)?)
    }

    /// [`Conv2d::forward`] of the channel concatenation of `parts`, without building it
    /// where the kernel can read the parts in place.
    pub fn forward_cat(&self, parts: &[&Tensor]) -> Result<Tensor> {
        Ok(self.conv.forward_cat(parts)?)
    }

    pub fn forward_act(&self, x: &Tensor, act: Act) -> Result<Tensor> {
        if act == Act::Relu {
            // Fused into the convolution's store where its path allows.
            return Ok(self.conv.forward_relu(x)?);
        }
        let mut y = self.forward(x)?;
        act.apply_(&mut y);
        Ok(y)
    }

    /// `act(forward_cat(parts))`, ReLU fused as in [`Conv2d::forward_act`].
    pub fn forward_cat_act(&self, parts: &[&Tensor], act: Act) -> Result<Tensor> {
        if act == Act::Relu {
            return Ok(self.conv.forward_cat_relu(parts)?);
        }
        let mut y = self.forward_cat(parts)?;
        act.apply_(&mut y);
        Ok(y)
    }
}

/// A 3-D convolution (`nn.Conv3d`), possibly with a BatchNorm folded in.
#[derive(Debug, Clone)]
pub struct Conv3d {
    weight: Tensor,
    bias: Option<Vec<f32>>,
    params: Conv3dParams,
}

impl Conv3d {
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        k: (usize, usize, usize),
        stride: (usize, usize, usize),
        padding: (usize, usize, usize),
        bias: bool,
    ) -> Result<Self> {
        let weight = vb.get("weight", &[cout, cin, k.0, k.1, k.2])?;
        let bias = if bias {
            Some(vec_of(vb.get("bias", &[cout])?))
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            params: Conv3dParams { stride, padding },
        })
    }

    pub fn fold_bn(self, bn: &WeightPath<'_>) -> Result<Self> {
        let c = self.weight.shape()[0];
        let [g, b, m, v] = load_bn(bn, c)?;
        let (weight, bias) =
            fold_batchnorm(&self.weight, self.bias.as_deref(), &g, &b, &m, &v, BN_EPS)?;
        Ok(Self {
            weight,
            bias: Some(bias),
            params: self.params,
        })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }

    /// The rows (along H) this layer makes of a slab of its input's rows
    /// ([`crate::slabs`]); 3-D kernels never take the Winograd path.
    pub fn band(&self, b: BandRows) -> Option<BandRows> {
        crate::slabs::conv(
            b,
            self.weight.shape()[3],
            self.params.stride.1,
            self.params.padding.1,
        )
    }

    /// # Shapes
    /// `[N, Cin, D, H, W] -> [N, Cout, D', H', W']`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(great_kernels::conv3d(
            x,
            &self.weight,
            self.bias.as_deref(),
            &self.params,
        )?)
    }
}

/// A 3x3x3, stride-1, padding-1 convolution evaluated one output depth slice at a time:
/// `out[d] = W1 * x[d] + W0 * x[d-1] + W2 * x[d+1]`, each term a 2-D 3x3 convolution with
/// the kernel's depth tap (zero slices outside the volume). The 2-D parts run on the fast
/// 2-D kernels (Winograd), and the input only has to exist one slice at a time, so a
/// producer can hand slices over without the whole input volume ever being built.
pub struct DepthSlicedConv3d {
    /// Depth taps 0, 1, 2 stacked on the output channels (`out` each): one convolution
    /// per input slice, whose input (Winograd) transform is then shared by the three
    /// output slices it feeds. Tap 1 carries the bias, taps 0 and 2 a zero bias (the
    /// Winograd path adds a bias of 0 to a bias-free conv too, so the sums are the same).
    taps: Conv2d,
    out: usize,
}

impl DepthSlicedConv3d {
    pub fn from_conv3d(c: &Conv3d) -> Result<Self> {
        let w = c.weight();
        let (o, ci) = match w.shape() {
            &[o, ci, 3, 3, 3] if c.params.stride == (1, 1, 1) && c.params.padding == (1, 1, 1) => {
                (o, ci)
            }
            s => {
                return Err(crate::ModelError::Input(format!(
                "depth slicing needs a 3x3x3 stride-1 padding-1 conv, got weight {s:?} with {:?}",
                c.params
            )))
            }
        };
        // Output channel kd * o + oc of the stacked kernel is tap kd of output channel oc.
        let mut t = vec![0f32; 3 * o * ci * 9];
        for (j, chunk) in t.chunks_exact_mut(9).enumerate() {
            let (kd, i) = (j / (o * ci), j % (o * ci));
            let src = (i * 3 + kd) * 9;
            chunk.copy_from_slice(&w.data()[src..src + 9]);
        }
        let bias = c.bias().map(|b| {
            let mut v = vec![0f32; 3 * o];
            v[o..2 * o].copy_from_slice(b);
            v
        });
        Ok(Self {
            taps: Conv2d::new(
                Tensor::new(&[3 * o, ci, 3, 3], t)?,
                bias,
                Conv2dParams::new(1, 1),
            )?,
            out: o,
        })
    }

    /// Runs over `d` depth slices: `input(i)` is asked for slice i (`[N, C, H, W]`) once,
    /// in order; `output(i, y)` receives output slice i (`[N, O, H, W]`) in order, as
    /// tap1(slice i) + tap0(slice i - 1) + tap2(slice i + 1), added in that order.
    pub fn forward_slices(
        &self,
        d: usize,
        mut input: impl FnMut(usize) -> Result<Tensor>,
        mut output: impl FnMut(usize, Tensor) -> Result<()>,
    ) -> Result<()> {
        let mut stream = self.stream();
        for i in 0..d {
            if let Some((j, y)) = stream.push(&input(i)?)? {
                output(j, y)?;
            }
        }
        match stream.finish()? {
            Some((j, y)) => output(j, y),
            None => Ok(()),
        }
    }

    /// Output channels (O of the 3-D kernel).
    pub fn out_channels(&self) -> usize {
        self.out
    }

    /// The rows (along H) this layer makes of a slab of its input's rows: those of its
    /// 2-D taps (on the Winograd path, whole tiles).
    pub fn band(&self, b: BandRows) -> Option<BandRows> {
        b.conv(RowConv::of(&self.taps))
    }

    /// The same convolution fed by a producer that pushes its slices (another depth-sliced
    /// convolution's outputs, so that two of them chain without the volume between them).
    pub fn stream(&self) -> DepthSliceStream<'_> {
        DepthSliceStream {
            conv: self,
            prev: None,
            cur: None,
            emitted: 0,
        }
    }

    /// Output slice i from the taps of input slices i - 1, i, i + 1 (the first and last
    /// slices have only two).
    fn combine(
        &self,
        cur: &Tensor,
        prev: Option<&Tensor>,
        next: Option<&Tensor>,
    ) -> Result<Tensor> {
        let o = self.out;
        let mut y = ops::narrow(cur, 1, o, o)?;
        if let Some(p) = prev {
            add_channels_(&mut y, p, 0)?;
        }
        if let Some(n) = next {
            add_channels_(&mut y, n, 2 * o)?;
        }
        Ok(y)
    }
}

/// [`DepthSlicedConv3d::stream`]: input slices go in with [`DepthSliceStream::push`] in
/// order; each output slice comes out as soon as the input slice after it is in, the last
/// from [`DepthSliceStream::finish`]. Holds the taps of two input slices.
pub struct DepthSliceStream<'a> {
    conv: &'a DepthSlicedConv3d,
    /// All three taps of input slices i - 1 and i.
    prev: Option<Tensor>,
    cur: Option<Tensor>,
    emitted: usize,
}

impl DepthSliceStream<'_> {
    /// Takes the next input slice `[N, C, H, W]`; returns (i, output slice i) for the
    /// slice before it, once there is one.
    pub fn push(&mut self, x: &Tensor) -> Result<Option<(usize, Tensor)>> {
        let next = self.conv.taps.forward(x)?;
        let Some(cur) = self.cur.take() else {
            self.cur = Some(next);
            return Ok(None);
        };
        let y = self.conv.combine(&cur, self.prev.as_ref(), Some(&next))?;
        self.prev = Some(cur);
        self.cur = Some(next);
        self.emitted += 1;
        Ok(Some((self.emitted - 1, y)))
    }

    /// The last output slice, if any slice was pushed.
    pub fn finish(mut self) -> Result<Option<(usize, Tensor)>> {
        match self.cur.take() {
            Some(cur) => {
                let y = self.conv.combine(&cur, self.prev.as_ref(), None)?;
                Ok(Some((self.emitted, y)))
            }
            None => Ok(None),
        }
    }
}

/// y += x[:, c0 .. c0 + C] for y `[N, C, H, W]` (elementwise as `ops::add_`, without a
/// copy of x's channel range).
fn add_channels_(y: &mut Tensor, x: &Tensor, c0: usize) -> Result<()> {
    use rayon::prelude::*;
    let (n, c, h, w) = y.dims4("add_channels_")?;
    let (xn, xc, xh, xw) = x.dims4("add_channels_")?;
    if (xn, xh, xw) != (n, h, w) || c0 + c > xc {
        return Err(crate::ModelError::Input(format!(
            "add_channels_: channels {c0}..{} of {:?} onto {:?}",
            c0 + c,
            x.shape(),
            y.shape()
        )));
    }
    let block = c * h * w;
    for (b, yb) in y.data_mut().chunks_mut(block.max(1)).enumerate() {
        let at = (b * xc + c0) * h * w;
        let xb = &x.data()[at..at + block];
        yb.par_chunks_mut(1 << 14)
            .zip(xb.par_chunks(1 << 14))
            .for_each(|(o, s)| o.iter_mut().zip(s).for_each(|(a, v)| *a += *v));
    }
    Ok(())
}

/// `nn.ConvTranspose2d` / `nn.ConvTranspose3d` with kernel 4, stride 2, padding 1 (the only
/// transposed convolutions GREAT-Stereo uses), possibly with a BatchNorm folded in.
#[derive(Debug, Clone)]
pub struct ConvTranspose {
    weight: Tensor,
    bias: Option<Vec<f32>>,
    is_3d: bool,
}

impl ConvTranspose {
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        is_3d: bool,
        bias: bool,
    ) -> Result<Self> {
        let shape: Vec<usize> = if is_3d {
            vec![cin, cout, 4, 4, 4]
        } else {
            vec![cin, cout, 4, 4]
        };
        let weight = vb.get("weight", &shape)?;
        let bias = if bias {
            Some(vec_of(vb.get("bias", &[cout])?))
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            is_3d,
        })
    }

    pub fn fold_bn(self, bn: &WeightPath<'_>) -> Result<Self> {
        let c = self.weight.shape()[1];
        let [g, b, m, v] = load_bn(bn, c)?;
        let (weight, bias) =
            fold_batchnorm_transposed(&self.weight, self.bias.as_deref(), &g, &b, &m, &v, BN_EPS)?;
        Ok(Self {
            weight,
            bias: Some(bias),
            is_3d: self.is_3d,
        })
    }

    /// The rows (along H) this layer makes of a slab of its input's rows.
    pub fn band(&self, b: BandRows) -> Option<BandRows> {
        crate::slabs::deconv(b)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let b = self.bias.as_deref();
        Ok(if self.is_3d {
            great_kernels::conv_transpose3d(x, &self.weight, b, (2, 2, 2), (1, 1, 1))?
        } else {
            great_kernels::conv_transpose2d(x, &self.weight, b, (2, 2), (1, 1))?
        })
    }
}

/// Kernel/stride/padding of a BasicConv, 2-D or 3-D.
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    pub k: (usize, usize, usize),
    pub stride: (usize, usize, usize),
    pub padding: (usize, usize, usize),
}

impl ConvSpec {
    /// Cubic (3-D) or square (2-D; the first entry is ignored) kernel.
    pub const fn cube(k: usize, s: usize, p: usize) -> Self {
        Self {
            k: (k, k, k),
            stride: (s, s, s),
            padding: (p, p, p),
        }
    }
}

enum ConvAny {
    D2(Conv2d),
    D3(Conv3d),
    T(ConvTranspose),
}

impl ConvAny {
    fn band(&self, b: BandRows) -> Option<BandRows> {
        match self {
            ConvAny::D2(c) => b.conv(RowConv::of(c)),
            ConvAny::D3(c) => c.band(b),
            ConvAny::T(c) => c.band(b),
        }
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            ConvAny::D2(c) => c.forward(x),
            ConvAny::D3(c) => c.forward(x),
            ConvAny::T(c) => c.forward(x),
        }
    }
}

/// Normalisation of a BasicConv-family block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Norm {
    /// BatchNorm at `<prefix>.bn`, folded into the conv.
    Batch,
    /// InstanceNorm (no parameters).
    Instance,
    None,
}

/// Which convolution a BasicConv wraps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConvKind {
    Conv2d,
    Conv3d,
    /// ConvTranspose2d, kernel 4, stride 2, padding 1.
    Deconv2d,
    /// ConvTranspose3d, kernel 4, stride 2, padding 1.
    Deconv3d,
}

/// `BasicConv` / `BasicConvIN`: conv (no bias) -> BN or IN -> LeakyReLU(0.01), each optional.
pub struct BasicConv {
    conv: ConvAny,
    norm: Norm,
    relu: bool,
}

impl BasicConv {
    /// `spec` is ignored for the transposed kinds (always kernel 4, stride 2, padding 1).
    pub fn load(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        kind: ConvKind,
        spec: ConvSpec,
        norm: Norm,
        relu: bool,
    ) -> Result<Self> {
        let cv = vb.pp("conv");
        let mut conv = match kind {
            ConvKind::Deconv2d | ConvKind::Deconv3d => ConvAny::T(ConvTranspose::load(
                &cv,
                cin,
                cout,
                kind == ConvKind::Deconv3d,
                false,
            )?),
            ConvKind::Conv3d => ConvAny::D3(Conv3d::load(
                &cv,
                cin,
                cout,
                spec.k,
                spec.stride,
                spec.padding,
                false,
            )?),
            ConvKind::Conv2d => ConvAny::D2(Conv2d::load(
                &cv,
                cin,
                cout,
                (spec.k.1, spec.k.2),
                Conv2dParams::hw(
                    (spec.stride.1, spec.stride.2),
                    (spec.padding.1, spec.padding.2),
                ),
                false,
            )?),
        };
        if norm == Norm::Batch {
            let bn = vb.pp("bn");
            conv = match conv {
                ConvAny::D2(c) => ConvAny::D2(c.fold_bn(&bn)?),
                ConvAny::D3(c) => ConvAny::D3(c.fold_bn(&bn)?),
                ConvAny::T(c) => ConvAny::T(c.fold_bn(&bn)?),
            };
        }
        Ok(Self { conv, norm, relu })
    }

    /// 2-D, square kernel, BatchNorm + LeakyReLU (the common `BasicConv(...)` call).
    pub fn bn2d(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        k: usize,
        s: usize,
        p: usize,
    ) -> Result<Self> {
        Self::load(
            vb,
            cin,
            cout,
            ConvKind::Conv2d,
            ConvSpec::cube(k, s, p),
            Norm::Batch,
            true,
        )
    }

    /// 2-D, square kernel, InstanceNorm + LeakyReLU (`BasicConvIN(...)`).
    pub fn in2d(
        vb: &WeightPath<'_>,
        cin: usize,
        cout: usize,
        k: usize,
        s: usize,
        p: usize,
    ) -> Result<Self> {
        Self::load(
            vb,
            cin,
            cout,
            ConvKind::Conv2d,
            ConvSpec::cube(k, s, p),
            Norm::Instance,
            true,
        )
    }

    /// 3-D, BatchNorm + LeakyReLU.
    pub fn bn3d(vb: &WeightPath<'_>, cin: usize, cout: usize, spec: ConvSpec) -> Result<Self> {
        Self::load(vb, cin, cout, ConvKind::Conv3d, spec, Norm::Batch, true)
    }

    /// The rows (along H) this block makes of a slab of its input's rows (InstanceNorm
    /// reads the whole map: no rows are exact through it).
    pub fn band(&self, b: BandRows) -> Option<BandRows> {
        match self.norm {
            Norm::Instance => None,
            _ => self.conv.band(b),
        }
    }

    /// # Shapes
    /// `[N, Cin, (D,) H, W] -> [N, Cout, (D',) H', W']`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = self.conv.forward(x)?;
        let act = if self.relu { Act::Leaky } else { Act::None };
        if self.norm == Norm::Instance {
            instance_norm_act_(&mut y, act)?;
        } else {
            act.apply_(&mut y);
        }
        Ok(y)
    }
}

/// `Conv2x` / `Conv2xIN` with deconv=True, concat=True, keep_concat=True (the only form
/// GREAT-IGEV uses): deconv(x) -> [nearest-resize to rem] -> cat(., rem) -> 3x3 conv.
pub struct Conv2x {
    conv1: BasicConv,
    conv2: BasicConv,
}

impl Conv2x {
    pub fn load(vb: &WeightPath<'_>, cin: usize, cout: usize, norm: Norm) -> Result<Self> {
        let conv1 = BasicConv::load(
            &vb.pp("conv1"),
            cin,
            cout,
            ConvKind::Deconv2d,
            ConvSpec::cube(4, 2, 1),
            norm,
            true,
        )?;
        let conv2 = BasicConv::load(
            &vb.pp("conv2"),
            cout * 2,
            cout * 2,
            ConvKind::Conv2d,
            ConvSpec::cube(3, 1, 1),
            norm,
            true,
        )?;
        Ok(Self { conv1, conv2 })
    }

    /// # Shapes
    /// x `[N, Cin, H/2, W/2]`, rem `[N, Cout, H, W]` -> `[N, 2*Cout, H, W]`
    pub fn forward(&self, x: &Tensor, rem: &Tensor) -> Result<Tensor> {
        let mut y = self.conv1.forward(x)?;
        let (_, _, rh, rw) = rem.dims4("Conv2x")?;
        let (_, _, yh, yw) = y.dims4("Conv2x")?;
        if (yh, yw) != (rh, rw) {
            y = ops::interpolate_nearest(&y, rh, rw)?;
        }
        self.conv2.forward(&ops::cat(&[&y, rem], 1)?)
    }
}

/// `nn.LayerNorm(c)` applied over the channel axis (`axis`) of a tensor.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f32,
}

impl LayerNorm {
    pub fn load(vb: &WeightPath<'_>, c: usize, eps: f32) -> Result<Self> {
        Ok(Self {
            weight: vec_of(vb.get("weight", &[c])?),
            bias: vec_of(vb.get("bias", &[c])?),
            eps,
        })
    }

    /// Weight, bias and eps for a fused kernel.
    pub fn params(&self) -> great_kernels::NormParams<'_> {
        great_kernels::NormParams {
            weight: &self.weight,
            bias: &self.bias,
            eps: self.eps,
        }
    }

    pub fn forward(&self, x: &Tensor, axis: usize) -> Result<Tensor> {
        Ok(ops::layer_norm_axis(
            x,
            axis,
            &self.weight,
            &self.bias,
            self.eps,
        )?)
    }
}

/// `nn.Linear(cin, cout)`.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Vec<f32>>,
}

impl Linear {
    pub fn load(vb: &WeightPath<'_>, cin: usize, cout: usize, bias: bool) -> Result<Self> {
        let weight = vb.get("weight", &[cout, cin])?;
        let bias = if bias {
            Some(vec_of(vb.get("bias", &[cout])?))
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// Weight and bias for a fused kernel; `None` for a layer without bias.
    pub fn params(&self) -> Option<great_kernels::LinearParams<'_>> {
        Some(great_kernels::LinearParams {
            weight: self.weight.data(),
            bias: self.bias.as_deref()?,
        })
    }

    /// From an already-shaped `[cout, cin]` weight (e.g. a 1x1 conv kernel reshaped).
    pub fn from_parts(weight: Tensor, bias: Option<Vec<f32>>) -> Self {
        Self { weight, bias }
    }

    /// # Shapes
    /// `[..., cin] -> [..., cout]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(great_kernels::linear(
            x,
            &self.weight,
            self.bias.as_deref(),
        )?)
    }
}
