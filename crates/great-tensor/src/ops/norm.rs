//! Normalisations: BatchNorm (eval), InstanceNorm, LayerNorm over one axis.

use crate::ops::reduce::axis_split;
use crate::{Result, Tensor, TensorError};
use rayon::prelude::*;

fn check_len(op: &'static str, name: &str, v: &[f32], n: usize) -> Result<()> {
    if v.len() != n {
        return Err(TensorError::ShapeMismatch {
            op,
            expected: format!("{name} of length {n}"),
            found: vec![v.len()],
        });
    }
    Ok(())
}

/// Eval-mode BatchNorm over axis 1 of an N,C,... tensor:
/// `(x - mean) / sqrt(var + eps) * weight + bias`.
pub fn batch_norm(
    x: &Tensor,
    mean: &[f32],
    var: &[f32],
    weight: &[f32],
    bias: &[f32],
    eps: f32,
) -> Result<Tensor> {
    let (outer, c, inner) = axis_split("batch_norm", x.shape(), 1)?;
    for (name, v) in [
        ("mean", mean),
        ("var", var),
        ("weight", weight),
        ("bias", bias),
    ] {
        check_len("batch_norm", name, v, c)?;
    }
    let mut out = x.clone();
    if inner == 0 {
        return Ok(out);
    }
    out.data_mut()
        .par_chunks_mut(inner)
        .enumerate()
        .for_each(|(i, plane)| {
            let ch = i % c;
            let scale = weight[ch] / (var[ch] + eps).sqrt();
            let shift = bias[ch] - mean[ch] * scale;
            plane.iter_mut().for_each(|v| *v = *v * scale + shift);
        });
    let _ = outer;
    Ok(out)
}

/// InstanceNorm without affine parameters over every (n, c) plane of an N,C,... tensor,
/// biased variance, as `nn.InstanceNorm2d/3d` in eval with track_running_stats=False.
pub fn instance_norm(x: &Tensor, eps: f32) -> Result<Tensor> {
    let mut out = x.clone();
    instance_norm_(&mut out, eps)?;
    Ok(out)
}

pub fn instance_norm_(x: &mut Tensor, eps: f32) -> Result<()> {
    if x.rank() < 3 {
        return Err(TensorError::Rank {
            op: "instance_norm",
            expected: 4,
            found: x.shape().to_vec(),
        });
    }
    let inner: usize = x.shape()[2..].iter().product();
    if inner == 0 {
        return Ok(());
    }
    x.data_mut().par_chunks_mut(inner).for_each(|plane| {
        // Two-pass in f64 accumulators: planes are up to ~10^5 elements and a one-pass
        // f32 variance would lose digits the f64 reference keeps.
        let n = plane.len() as f64;
        let mean = plane.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = plane
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        let inv = 1.0 / (var + eps as f64).sqrt();
        plane
            .iter_mut()
            .for_each(|v| *v = ((*v as f64 - mean) * inv) as f32);
    });
    Ok(())
}

/// LayerNorm over axis `axis` only (the channel axis of NCHW in GREAT's `to_3d` pattern,
/// or the last axis), with per-element weight and bias of that axis's length.
pub fn layer_norm_axis(
    x: &Tensor,
    axis: usize,
    weight: &[f32],
    bias: &[f32],
    eps: f32,
) -> Result<Tensor> {
    let (outer, size, inner) = axis_split("layer_norm", x.shape(), axis)?;
    check_len("layer_norm", "weight", weight, size)?;
    check_len("layer_norm", "bias", bias, size)?;
    let mut out = x.clone();
    if size == 0 || inner == 0 {
        return Ok(out);
    }
    let _ = outer;
    out.data_mut().par_chunks_mut(size * inner).for_each(|blk| {
        if inner == 1 {
            norm_row(blk, weight, bias, eps);
        } else {
            let mut col = vec![0.0f32; size];
            for k in 0..inner {
                for i in 0..size {
                    col[i] = blk[i * inner + k];
                }
                norm_row(&mut col, weight, bias, eps);
                for i in 0..size {
                    blk[i * inner + k] = col[i];
                }
            }
        }
    });
    Ok(out)
}

#[inline]
fn norm_row(row: &mut [f32], weight: &[f32], bias: &[f32], eps: f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / (var + eps).sqrt();
    for (i, v) in row.iter_mut().enumerate() {
        *v = (*v - mean) * inv * weight[i] + bias[i];
    }
}
