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
    instance_norm_map_(x, eps, |v| v)
}

/// [`instance_norm_`] with `f` applied to every normalised value in the same pass (the
/// activation after a norm, `relu(norm(x))`): the same bits as the norm followed by `f`,
/// with one pass over the map fewer (at full resolution a RAFT feature map is 245 MB, and
/// the separate activation pass read and wrote all of it).
pub fn instance_norm_map_(
    x: &mut Tensor,
    eps: f32,
    f: impl Fn(f32) -> f32 + Sync + Send,
) -> Result<()> {
    let Some((inner, row)) = instance_planes(x)? else {
        return Ok(());
    };
    x.data_mut().par_chunks_mut(inner).for_each(|plane| {
        let (mean, inv) = plane_stats(plane, row).mean_inv(eps);
        normalize_plane_map(plane, mean, inv, &f);
    });
    Ok(())
}

/// [`instance_norm_map_`] whose function also takes the element of `other` (same shape) at
/// the same index: a residual block's `relu(relu(norm(y)) + skip)` in the norm's own pass,
/// the same bits as the norm, the activation and the sum one after another.
pub fn instance_norm_zip_(
    x: &mut Tensor,
    eps: f32,
    other: &Tensor,
    f: impl Fn(f32, f32) -> f32 + Sync + Send,
) -> Result<()> {
    if other.shape() != x.shape() {
        return Err(TensorError::ShapeMismatch {
            op: "instance_norm_zip_",
            expected: format!("{:?}", x.shape()),
            found: other.shape().to_vec(),
        });
    }
    let Some((inner, row)) = instance_planes(x)? else {
        return Ok(());
    };
    x.data_mut()
        .par_chunks_mut(inner)
        .zip(other.data().par_chunks(inner))
        .for_each(|(plane, o)| {
            let (mean, inv) = plane_stats(plane, row).mean_inv(eps);
            for (v, &b) in plane.iter_mut().zip(o) {
                *v = f(((*v as f64 - mean) * inv) as f32, b);
            }
        });
    Ok(())
}

/// The plane size and row length of an InstanceNorm input (rank 3 or more); `None` for
/// empty planes, which stay as they are.
fn instance_planes(x: &Tensor) -> Result<Option<(usize, usize)>> {
    if x.rank() < 3 {
        return Err(TensorError::Rank {
            op: "instance_norm",
            expected: 4,
            found: x.shape().to_vec(),
        });
    }
    let inner: usize = x.shape()[2..].iter().product();
    let row = x.shape()[x.rank() - 1].max(1);
    Ok((inner > 0).then_some((inner, row)))
}

/// A plane's statistics fed row by row, as a banded caller feeds them ([`PlaneStats`]).
fn plane_stats(plane: &[f32], row: usize) -> PlaneStats {
    let mut stats = PlaneStats::default();
    plane.chunks(row).for_each(|r| stats.push_row(r));
    stats
}

/// InstanceNorm statistics of one plane, fed its rows in order: a plane computed a band of
/// rows at a time (crate users' lean plans) gets the same bits as the whole plane, since
/// [`instance_norm_`] itself feeds the rows one by one.
///
/// Each row's mean and squared deviations are summed two-pass in f64 (a one-pass f32
/// variance would lose digits the f64 reference keeps), and rows are merged with Chan's
/// update, which stays exact to f64 rounding however far the row means are apart.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlaneStats {
    n: f64,
    mean: f64,
    m2: f64,
}

impl PlaneStats {
    /// Adds the next row of the plane.
    pub fn push_row(&mut self, row: &[f32]) {
        if row.is_empty() {
            return;
        }
        let nb = row.len() as f64;
        let mean_b = lane_sum_f64(row, |v| v) / nb;
        let m2_b = lane_sum_f64(row, |v| (v - mean_b) * (v - mean_b));
        if self.n == 0.0 {
            *self = Self {
                n: nb,
                mean: mean_b,
                m2: m2_b,
            };
            return;
        }
        let n = self.n + nb;
        let delta = mean_b - self.mean;
        self.mean += delta * (nb / n);
        self.m2 += m2_b + delta * delta * (self.n * nb / n);
        self.n = n;
    }

    /// The mean and `1 / sqrt(var + eps)` (biased variance) of the rows pushed.
    pub fn mean_inv(&self, eps: f32) -> (f64, f64) {
        let var = if self.n > 0.0 { self.m2 / self.n } else { 0.0 };
        (self.mean, 1.0 / (var + eps as f64).sqrt())
    }
}

/// `(v - mean) * inv` over a plane (or a band of its rows), as [`instance_norm_`] does.
pub fn normalize_plane(plane: &mut [f32], mean: f64, inv: f64) {
    normalize_plane_map(plane, mean, inv, |v| v);
}

/// [`normalize_plane`], then `f` on each value in the same pass ([`instance_norm_map_`]).
pub fn normalize_plane_map(plane: &mut [f32], mean: f64, inv: f64, f: impl Fn(f32) -> f32) {
    plane
        .iter_mut()
        .for_each(|v| *v = f(((*v as f64 - mean) * inv) as f32));
}

/// Sum of f(x) over `x` in f64, element i in lane i % 4, lanes added in a fixed tree.
#[inline]
fn lane_sum_f64(x: &[f32], f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0f64; 4];
    let mut chunks = x.chunks_exact(4);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v as f64);
        }
    }
    for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
        *a += f(v as f64);
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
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
    if inner == 1 {
        out.data_mut()
            .par_chunks_mut(size)
            .for_each(|row| norm_row(row, weight, bias, eps));
        return Ok(out);
    }
    // Strided (the channel axis of NCHW): work items of NORM_COLS neighbouring columns,
    // each normalised with norm_row's operations in its order (the same bits), the
    // columns side by side so the loops vectorise and read whole cache lines.
    let per_block = inner.div_ceil(NORM_COLS);
    let dst = SendPtr(out.data_mut().as_mut_ptr());
    (0..outer * per_block).into_par_iter().for_each(|item| {
        let (o, j0) = (item / per_block, (item % per_block) * NORM_COLS);
        let cols = NORM_COLS.min(inner - j0);
        // SAFETY: block o is [size, inner] at o * size * inner; this item alone touches
        // its columns j0 .. j0 + cols of every row.
        let at = |i: usize| unsafe {
            std::slice::from_raw_parts_mut(dst.get().add((o * size + i) * inner + j0), cols)
        };
        let n = size as f32;
        let mut mean = [0.0f32; NORM_COLS];
        let mut var = [0.0f32; NORM_COLS];
        let (mean, var) = (&mut mean[..cols], &mut var[..cols]);
        for i in 0..size {
            mean.iter_mut()
                .zip(at(i).iter())
                .for_each(|(m, &v)| *m += v);
        }
        mean.iter_mut().for_each(|m| *m /= n);
        for i in 0..size {
            var.iter_mut()
                .zip(at(i).iter())
                .zip(mean.iter())
                .for_each(|((s, &v), &m)| *s += (v - m) * (v - m));
        }
        var.iter_mut()
            .for_each(|s| *s = 1.0 / (*s / n + eps).sqrt());
        for i in 0..size {
            let (w, b) = (weight[i], bias[i]);
            at(i)
                .iter_mut()
                .zip(mean.iter())
                .zip(var.iter())
                .for_each(|((v, &m), &inv)| *v = (*v - m) * inv * w + b);
        }
    });
    Ok(out)
}

/// Columns per work item of the strided LayerNorm (two 1 KiB accumulators on the stack).
const NORM_COLS: usize = 256;

use super::SendPtr;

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

#[cfg(test)]
mod tests {
    use super::*;

    /// A plane of `rows x w` values around `offset`, different at every element.
    fn plane(rows: usize, w: usize, offset: f32) -> Vec<f32> {
        (0..rows * w)
            .map(|i| offset + ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * (1.0 + (i / w) as f32))
            .collect()
    }

    fn f64_mean_var(x: &[f32]) -> (f64, f64) {
        let n = x.len() as f64;
        let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        (mean, var)
    }

    #[test]
    fn plane_stats_merge_rows_as_exactly_as_a_float64_two_pass() {
        // Row means far apart (the spread grows by row) on a large offset: a one-pass
        // sum of squares would cancel; Chan's merge must not.
        for offset in [0.0, 1e3, 1e5] {
            let (rows, w) = (37, 61);
            let x = plane(rows, w, offset);
            let mut s = PlaneStats::default();
            x.chunks(w).for_each(|r| s.push_row(r));
            let (mean, var) = f64_mean_var(&x);
            let (m, inv) = s.mean_inv(0.0);
            assert!((m - mean).abs() <= 1e-12 * mean.abs().max(1.0), "{offset}");
            let v = 1.0 / (inv * inv);
            assert!(
                (v - var).abs() <= 1e-10 * var,
                "offset {offset}: {v} vs {var}"
            );
        }
    }

    #[test]
    fn instance_norm_is_the_rows_fed_in_order() {
        let (rows, w) = (23, 17);
        let x = plane(rows, w, 3.0);
        let mut t = Tensor::new(&[1, 1, rows, w], x.clone()).unwrap();
        instance_norm_(&mut t, 1e-5).unwrap();
        // The same rows pushed in bands of any size, then normalised band by band.
        for band in [1, 4, 9, rows] {
            let mut s = PlaneStats::default();
            for chunk in x.chunks(band * w) {
                chunk.chunks(w).for_each(|r| s.push_row(r));
            }
            let (mean, inv) = s.mean_inv(1e-5);
            let mut y = x.clone();
            for chunk in y.chunks_mut(band * w) {
                normalize_plane(chunk, mean, inv);
            }
            assert!(y
                .iter()
                .zip(t.data())
                .all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }
}
