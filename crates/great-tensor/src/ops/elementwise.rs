//! Activations and broadcasting arithmetic.

use crate::{Result, Tensor, TensorError};
use ndarray::{IxDyn, Zip};
use rayon::prelude::*;

/// ReLU that passes NaN through as torch does (`f32::max(NaN, 0)` would give 0 and hide a
/// broken input).
#[inline]
pub fn relu_f(x: f32) -> f32 {
    if x < 0.0 {
        0.0
    } else {
        x
    }
}
#[inline]
pub fn relu6_f(x: f32) -> f32 {
    x.clamp(0.0, 6.0)
}
/// LeakyReLU with torch's default slope of 0.01 when called through [`leaky_relu`].
#[inline]
pub fn leaky_relu_f(x: f32, slope: f32) -> f32 {
    if x >= 0.0 {
        x
    } else {
        x * slope
    }
}
#[inline]
pub fn sigmoid_f(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}
#[inline]
pub fn silu_f(x: f32) -> f32 {
    x * sigmoid_f(x)
}
#[inline]
pub fn tanh_f(x: f32) -> f32 {
    x.tanh()
}

/// torch.nn.LeakyReLU() default negative slope.
pub const LEAKY_SLOPE: f32 = 0.01;

pub fn relu(x: &Tensor) -> Tensor {
    x.map(relu_f)
}
pub fn relu6(x: &Tensor) -> Tensor {
    x.map(relu6_f)
}
pub fn leaky_relu(x: &Tensor, slope: f32) -> Tensor {
    x.map(move |v| leaky_relu_f(v, slope))
}
pub fn sigmoid(x: &Tensor) -> Tensor {
    x.map(sigmoid_f)
}
pub fn silu(x: &Tensor) -> Tensor {
    x.map(silu_f)
}
pub fn tanh(x: &Tensor) -> Tensor {
    x.map(tanh_f)
}
pub fn relu_(x: &mut Tensor) {
    x.map_inplace(relu_f)
}
pub fn relu6_(x: &mut Tensor) {
    x.map_inplace(relu6_f)
}
pub fn leaky_relu_(x: &mut Tensor, slope: f32) {
    x.map_inplace(move |v| leaky_relu_f(v, slope))
}
pub fn sigmoid_(x: &mut Tensor) {
    x.map_inplace(sigmoid_f)
}
pub fn silu_(x: &mut Tensor) {
    x.map_inplace(silu_f)
}
pub fn tanh_(x: &mut Tensor) {
    x.map_inplace(tanh_f)
}

/// The numpy/torch broadcast of two shapes.
pub fn broadcast_shape(op: &'static str, a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for i in 0..n {
        let da = if i + a.len() >= n {
            a[i + a.len() - n]
        } else {
            1
        };
        let db = if i + b.len() >= n {
            b[i + b.len() - n]
        } else {
            1
        };
        out[i] = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return Err(TensorError::ShapeMismatch {
                op,
                expected: format!("a shape broadcastable with {a:?}"),
                found: b.to_vec(),
            });
        };
    }
    Ok(out)
}

/// Element-wise `f(a, b)` with broadcasting.
pub fn binary(
    op: &'static str,
    a: &Tensor,
    b: &Tensor,
    f: impl Fn(f32, f32) -> f32 + Sync + Send,
) -> Result<Tensor> {
    if a.shape() == b.shape() {
        let mut out = a.clone();
        out.data_mut()
            .par_chunks_mut(1 << 14)
            .zip(b.data().par_chunks(1 << 14))
            .for_each(|(o, bb)| {
                for (x, y) in o.iter_mut().zip(bb) {
                    *x = f(*x, *y);
                }
            });
        return Ok(out);
    }
    let shape = broadcast_shape(op, a.shape(), b.shape())?;
    let mut out = Tensor::zeros(&shape);
    let av = a.view();
    let bv = b.view();
    let ab = av
        .broadcast(IxDyn(&shape))
        .ok_or_else(|| shape_err(op, a, &shape))?;
    let bb = bv
        .broadcast(IxDyn(&shape))
        .ok_or_else(|| shape_err(op, b, &shape))?;
    Zip::from(&mut out.view_mut())
        .and(&ab)
        .and(&bb)
        .for_each(|o, &x, &y| *o = f(x, y));
    Ok(out)
}

/// In-place `a = f(a, b)` where `b` broadcasts to `a`'s shape.
pub fn binary_(
    op: &'static str,
    a: &mut Tensor,
    b: &Tensor,
    f: impl Fn(f32, f32) -> f32 + Sync + Send,
) -> Result<()> {
    if a.shape() == b.shape() {
        a.data_mut()
            .par_chunks_mut(1 << 14)
            .zip(b.data().par_chunks(1 << 14))
            .for_each(|(o, bb)| {
                for (x, y) in o.iter_mut().zip(bb) {
                    *x = f(*x, *y);
                }
            });
        return Ok(());
    }
    let shape = a.shape().to_vec();
    let bv = b.view();
    let bb = bv
        .broadcast(IxDyn(&shape))
        .ok_or_else(|| shape_err(op, b, &shape))?;
    Zip::from(&mut a.view_mut())
        .and(&bb)
        .for_each(|o, &y| *o = f(*o, y));
    Ok(())
}

fn shape_err(op: &'static str, t: &Tensor, target: &[usize]) -> TensorError {
    TensorError::ShapeMismatch {
        op,
        expected: format!("a shape that broadcasts to {target:?}"),
        found: t.shape().to_vec(),
    }
}

pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary("add", a, b, |x, y| x + y)
}
pub fn sub(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary("sub", a, b, |x, y| x - y)
}
pub fn mul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary("mul", a, b, |x, y| x * y)
}
pub fn div(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary("div", a, b, |x, y| x / y)
}
pub fn add_(a: &mut Tensor, b: &Tensor) -> Result<()> {
    binary_("add_", a, b, |x, y| x + y)
}
/// `a = relu(a + b)` in one pass (a residual block's end: at full resolution each of the
/// two separate passes was a 123 MB read and write); the bits of `add_` then `relu_`.
pub fn add_relu_(a: &mut Tensor, b: &Tensor) -> Result<()> {
    binary_("add_relu_", a, b, |x, y| relu_f(x + y))
}
pub fn mul_(a: &mut Tensor, b: &Tensor) -> Result<()> {
    binary_("mul_", a, b, |x, y| x * y)
}
pub fn add_scalar(a: &Tensor, s: f32) -> Tensor {
    a.map(move |x| x + s)
}
pub fn mul_scalar(a: &Tensor, s: f32) -> Tensor {
    a.map(move |x| x * s)
}
