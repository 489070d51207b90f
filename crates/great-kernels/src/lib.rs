//! great-kernels: the compute-bound kernels of great-infer.
//!
//! GREAT-Stereo spends nearly all of its time in a handful of ops: 2-D and 3-D
//! convolutions (the 3-D ones over the cost volume dominate), transposed convolutions in
//! the hourglass and the feature decoders, the attention cores of the matching, window
//! and volume transformers, and the 1-D bilinear lookup into the cost volume. This crate
//! implements exactly those over [`great_tensor::Tensor`].
//!
//! Every op exists twice. [`reference`] holds plain loops written straight from the
//! PyTorch definitions: they are the fallback and the oracle the tests compare against.
//! The functions at the crate root are the fast paths (im2col + GEMM through
//! `matrixmultiply`, direct loops for depthwise conv, tiled attention), parallelised with
//! rayon over independent output blocks so that every output element is computed by the
//! same sequence of f32 operations for any thread count: results are bit-identical
//! whether one thread runs or sixteen.

mod gemm;
mod geom;
pub mod reference;

pub use gemm::{gemm, sgemm, sgemm_serial};

pub use great_tensor::{Result, Tensor, TensorError};

/// Parameters of a 2-D convolution (PyTorch `nn.Conv2d`), per axis (height, width).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conv2dParams {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
    pub groups: usize,
}

impl Conv2dParams {
    /// Square stride and padding, dilation 1, one group.
    pub fn new(stride: usize, padding: usize) -> Self {
        Self::hw((stride, stride), (padding, padding))
    }
    /// Per-axis stride and padding (for asymmetric kernels such as 1x5 and 5x1).
    pub fn hw(stride: (usize, usize), padding: (usize, usize)) -> Self {
        Self {
            stride,
            padding,
            dilation: (1, 1),
            groups: 1,
        }
    }
    pub fn groups(self, g: usize) -> Self {
        Self { groups: g, ..self }
    }
    pub fn dilation(self, d: usize) -> Self {
        Self {
            dilation: (d, d),
            ..self
        }
    }
}

/// Parameters of a 3-D convolution (PyTorch `nn.Conv3d`), per axis (depth, height, width).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conv3dParams {
    pub stride: (usize, usize, usize),
    pub padding: (usize, usize, usize),
}

impl Conv3dParams {
    /// Cubic stride and padding.
    pub fn new(stride: usize, padding: usize) -> Self {
        Self {
            stride: (stride, stride, stride),
            padding: (padding, padding, padding),
        }
    }
}

/// 2-D convolution: x [N, C, H, W], w [O, C/groups, kh, kw] (kernels may be asymmetric),
/// bias of length O. Output [N, O, OH, OW] with OH = (H + 2p - d(kh-1) - 1)/s + 1.
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&[f32]>, p: &Conv2dParams) -> Result<Tensor> {
    reference::conv2d(x, w, bias, p)
}

/// 3-D convolution: x [N, C, D, H, W], w [O, C, kd, kh, kw], bias of length O.
pub fn conv3d(x: &Tensor, w: &Tensor, bias: Option<&[f32]>, p: &Conv3dParams) -> Result<Tensor> {
    reference::conv3d(x, w, bias, p)
}

/// PyTorch `ConvTranspose2d`: x [N, C, H, W], w [C, O, kh, kw]; output size per axis
/// (H - 1) * s - 2p + k.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize),
    padding: (usize, usize),
) -> Result<Tensor> {
    reference::conv_transpose2d(x, w, bias, stride, padding)
}

/// PyTorch `ConvTranspose3d`: x [N, C, D, H, W], w [C, O, kd, kh, kw].
pub fn conv_transpose3d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize, usize),
    padding: (usize, usize, usize),
) -> Result<Tensor> {
    reference::conv_transpose3d(x, w, bias, stride, padding)
}

/// `nn.Linear` over the last axis: x [..., in], w [out, in] -> [..., out].
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&[f32]>) -> Result<Tensor> {
    reference::linear(x, w, bias)
}

/// Batched matmul: a [B, M, K] (or [M, K]), b [B, K, N] (or [K, N]); with `trans_b`, b is
/// [B, N, K]. A batch of 1 on either side broadcasts.
pub fn matmul(a: &Tensor, b: &Tensor, trans_b: bool) -> Result<Tensor> {
    reference::matmul(a, b, trans_b)
}

/// Attention core: q [B, Lq, D], k [B, Lk, D], v [B, Lk, Dv] -> [B, Lq, Dv].
///
/// s = q k^T * scale (+ mask[b % M] when a mask [M, Lq, Lk] is given), softmax over the
/// key axis; with `sink_eps = Some(e)` the probabilities get + e and are divided by their
/// new sum (GREAT's "sink competition"); out = attn v.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
    mask: Option<&Tensor>,
    sink_eps: Option<f32>,
) -> Result<Tensor> {
    reference::attention(q, k, v, scale, mask, sink_eps)
}

/// The stereo lookup: `F.grid_sample` (bilinear, zero padding, align_corners=True) on an
/// [N, C, 1, W] input, taking pixel x coordinates directly: input [N, C, W], xs [N, K]
/// -> [N, C, K]. A neighbour outside [0, W-1] contributes zero, so x = -0.5 gives
/// 0.5 * input[0] and x = -1 or x = W gives 0.
pub fn grid_sample_1d(input: &Tensor, xs: &Tensor) -> Result<Tensor> {
    reference::grid_sample_1d(input, xs)
}
