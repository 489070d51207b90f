//! Softmax and reductions along one axis.

use crate::{Result, Tensor, TensorError};
use rayon::prelude::*;

/// Splits a shape at `axis` into (outer, size, inner) so that element (o, i, k) sits at
/// `(o * size + i) * inner + k`.
pub fn axis_split(op: &'static str, shape: &[usize], axis: usize) -> Result<(usize, usize, usize)> {
    if axis >= shape.len() {
        return Err(TensorError::Axis {
            op,
            axis,
            shape: shape.to_vec(),
        });
    }
    Ok((
        shape[..axis].iter().product(),
        shape[axis],
        shape[axis + 1..].iter().product(),
    ))
}

/// Softmax along `axis`. With `sink_eps = Some(e)` it is the "sink competition" variant
/// used by GREAT's attentions: softmax, add `e`, divide by the new sum.
pub fn softmax_with(x: &Tensor, axis: usize, sink_eps: Option<f32>) -> Result<Tensor> {
    let mut out = x.clone();
    softmax_with_(&mut out, axis, sink_eps)?;
    Ok(out)
}

/// [`softmax_with`] in place (for large logit tensors that need not be kept).
pub fn softmax_with_(x: &mut Tensor, axis: usize, sink_eps: Option<f32>) -> Result<()> {
    let (outer, size, inner) = axis_split("softmax", x.shape(), axis)?;
    // An empty axis or empty trailing block has nothing to normalise (and a zero chunk
    // length would make `par_chunks_mut` panic).
    if size == 0 || inner == 0 {
        return Ok(());
    }
    x.data_mut()
        .par_chunks_mut(size * inner)
        .take(outer)
        .for_each(|blk| {
            if inner == 1 {
                softmax_slice(blk, sink_eps);
                return;
            }
            let mut col = vec![0.0f32; size];
            for k in 0..inner {
                for i in 0..size {
                    col[i] = blk[i * inner + k];
                }
                softmax_slice(&mut col, sink_eps);
                for i in 0..size {
                    blk[i * inner + k] = col[i];
                }
            }
        });
    Ok(())
}

pub fn softmax(x: &Tensor, axis: usize) -> Result<Tensor> {
    softmax_with(x, axis, None)
}

/// Softmax, +eps, renormalise (GREAT's "sink competition").
pub fn sink_softmax(x: &Tensor, axis: usize, eps: f32) -> Result<Tensor> {
    softmax_with(x, axis, Some(eps))
}

/// In-place softmax of one contiguous row, optionally with the sink-competition step.
#[inline]
pub fn softmax_slice(row: &mut [f32], sink_eps: Option<f32>) {
    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0f32;
    for v in row.iter_mut() {
        *v = (*v - m).exp();
        s += *v;
    }
    let inv = 1.0 / s;
    match sink_eps {
        None => row.iter_mut().for_each(|v| *v *= inv),
        Some(eps) => {
            let mut s2 = 0.0f32;
            for v in row.iter_mut() {
                *v = *v * inv + eps;
                s2 += *v;
            }
            let inv2 = 1.0 / s2;
            row.iter_mut().for_each(|v| *v *= inv2);
        }
    }
}

fn reduce_axis(
    op: &'static str,
    x: &Tensor,
    axis: usize,
    init: f32,
    f: impl Fn(f32, f32) -> f32,
    fin: impl Fn(f32, usize) -> f32,
) -> Result<Tensor> {
    let (outer, size, inner) = axis_split(op, x.shape(), axis)?;
    let mut shape = x.shape().to_vec();
    shape[axis] = 1;
    let mut data = vec![init; outer * inner];
    let src = x.data();
    for o in 0..outer {
        let dst = &mut data[o * inner..(o + 1) * inner];
        for i in 0..size {
            let row = &src[(o * size + i) * inner..(o * size + i + 1) * inner];
            for (d, &v) in dst.iter_mut().zip(row) {
                *d = f(*d, v);
            }
        }
        dst.iter_mut().for_each(|d| *d = fin(*d, size));
    }
    Tensor::new(&shape, data)
}

/// Sum along `axis` in f64 accumulators, rounded once to f32. Channel means over C = 128
/// and plane sums over ~10^4 elements would otherwise carry an f32 error growing with the
/// length; f64 keeps the result within one rounding of the truth at no measurable cost
/// (the op is memory-bound).
fn sum_axis_f64(op: &'static str, x: &Tensor, axis: usize, scale_by_len: bool) -> Result<Tensor> {
    let (outer, size, inner) = axis_split(op, x.shape(), axis)?;
    let mut shape = x.shape().to_vec();
    shape[axis] = 1;
    let src = x.data();
    let mut acc = vec![0.0f64; inner];
    let mut data = Vec::with_capacity(outer * inner);
    for o in 0..outer {
        acc.iter_mut().for_each(|a| *a = 0.0);
        for i in 0..size {
            let row = &src[(o * size + i) * inner..(o * size + i + 1) * inner];
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v as f64;
            }
        }
        let div = if scale_by_len { size as f64 } else { 1.0 };
        data.extend(acc.iter().map(|&a| (a / div) as f32));
    }
    Tensor::new(&shape, data)
}

/// Mean along `axis`, keeping it as size 1 (NaN for an empty axis, like torch).
pub fn mean_axis(x: &Tensor, axis: usize) -> Result<Tensor> {
    sum_axis_f64("mean_axis", x, axis, true)
}

/// Sum along `axis`, keeping it as size 1.
pub fn sum_axis(x: &Tensor, axis: usize) -> Result<Tensor> {
    sum_axis_f64("sum_axis", x, axis, false)
}

/// Max along `axis`, keeping it as size 1 (NaN-propagating like torch.max).
pub fn max_axis(x: &Tensor, axis: usize) -> Result<Tensor> {
    reduce_axis(
        "max_axis",
        x,
        axis,
        f32::NEG_INFINITY,
        |a, b| {
            if a.is_nan() || b.is_nan() {
                f32::NAN
            } else {
                a.max(b)
            }
        },
        |s, _| s,
    )
}
