//! Layout ops: permute, concat, split, narrow, roll, padding.

use crate::{Result, Tensor, TensorError};
use ndarray::{Axis, Slice};

/// Reorders axes (`torch.permute`), producing a contiguous copy.
pub fn permute(x: &Tensor, axes: &[usize]) -> Result<Tensor> {
    let mut seen = vec![false; x.rank()];
    if axes.len() != x.rank()
        || axes
            .iter()
            .any(|&a| a >= x.rank() || std::mem::replace(&mut seen[a], true))
    {
        return Err(TensorError::Invalid {
            op: "permute",
            msg: format!(
                "axes {axes:?} are not a permutation for shape {:?}",
                x.shape()
            ),
        });
    }
    if let Some((_outer, r, c)) = as_batched_transpose(x.shape(), axes) {
        let out_shape: Vec<usize> = axes.iter().map(|&a| x.shape()[a]).collect();
        return Tensor::new(&out_shape, batched_transpose(x.data(), r, c));
    }
    let out_shape: Vec<usize> = axes.iter().map(|&a| x.shape()[a]).collect();
    Tensor::new(&out_shape, strided_permute(x.data(), x.shape(), axes))
}

/// Any permute as a gather along output rows, rows in parallel (ndarray's standard-layout
/// copy runs on one thread: 0.5 s of a GREAT-IGEV run with the pool idle).
fn strided_permute(src: &[f32], shape: &[usize], axes: &[usize]) -> Vec<f32> {
    use rayon::prelude::*;
    let rank = shape.len();
    let mut out = vec![0f32; src.len()];
    if rank == 0 || src.is_empty() {
        out.copy_from_slice(src);
        return out;
    }
    let mut stride = vec![1usize; rank];
    for i in (0..rank - 1).rev() {
        stride[i] = stride[i + 1] * shape[i + 1];
    }
    let out_shape: Vec<usize> = axes.iter().map(|&a| shape[a]).collect();
    // Source stride of each output axis.
    let step: Vec<usize> = axes.iter().map(|&a| stride[a]).collect();
    let row = out_shape[rank - 1];
    out.par_chunks_mut(row)
        .with_min_len((1 << 12) / row + 1)
        .enumerate()
        .for_each(|(r, dst)| {
            let (mut rest, mut at) = (r, 0);
            for k in (0..rank - 1).rev() {
                at += (rest % out_shape[k]) * step[k];
                rest /= out_shape[k];
            }
            let last = step[rank - 1];
            for (j, d) in dst.iter_mut().enumerate() {
                *d = src[at + j * last];
            }
        });
    out
}

/// When `axes` keeps a leading run of axes in place and swaps the two blocks after it
/// (e.g. NCHW -> NHWC is (0, 2, 3, 1), NHWC -> NCHW is (0, 3, 1, 2)), the permute is a
/// batch of 2-D transposes `[outer, r, c] -> [outer, c, r]`: returns (outer, r, c).
fn as_batched_transpose(shape: &[usize], axes: &[usize]) -> Option<(usize, usize, usize)> {
    let n = axes.len();
    let a = axes
        .iter()
        .enumerate()
        .take_while(|&(i, &v)| i == v)
        .count();
    if a == n {
        return None;
    }
    // axes[a..] must be b, b+1, .., n-1, a, a+1, .., b-1 for some a < b < n.
    let b = axes[a];
    let rotated = (a..n).all(|i| {
        let k = i - a;
        let expect = if k < n - b { b + k } else { a + (k - (n - b)) };
        axes[i] == expect
    });
    if !rotated || b <= a {
        return None;
    }
    let outer = shape[..a].iter().product();
    let r = shape[a..b].iter().product();
    let c = shape[b..].iter().product();
    Some((outer, r, c))
}

/// `[outer, r, c] -> [outer, c, r]` in cache blocks, planes in parallel.
fn batched_transpose(src: &[f32], r: usize, c: usize) -> Vec<f32> {
    use rayon::prelude::*;
    const B: usize = 32;
    let mut out = vec![0f32; src.len()];
    if r == 0 || c == 0 {
        return out;
    }
    // Parallel over (plane, block of B output rows): each writes a disjoint slab.
    out.par_chunks_mut(r * c)
        .enumerate()
        .for_each(|(o, plane_out)| {
            let plane = &src[o * r * c..(o + 1) * r * c];
            plane_out
                .par_chunks_mut(B * r)
                .enumerate()
                .for_each(|(jb, slab)| {
                    let j0 = jb * B;
                    let nj = slab.len() / r;
                    for i0 in (0..r).step_by(B) {
                        let ni = B.min(r - i0);
                        for jj in 0..nj {
                            let dst = &mut slab[jj * r + i0..jj * r + i0 + ni];
                            for (ii, d) in dst.iter_mut().enumerate() {
                                *d = plane[(i0 + ii) * c + j0 + jj];
                            }
                        }
                    }
                });
        });
    out
}

/// Concatenates along `axis`; all other sizes must agree.
pub fn cat(xs: &[&Tensor], axis: usize) -> Result<Tensor> {
    let first = xs.first().ok_or(TensorError::Invalid {
        op: "cat",
        msg: "no tensors".into(),
    })?;
    if axis >= first.rank() {
        return Err(TensorError::Axis {
            op: "cat",
            axis,
            shape: first.shape().to_vec(),
        });
    }
    let mut shape = first.shape().to_vec();
    shape[axis] = 0;
    for x in xs {
        let ok = x.rank() == first.rank()
            && x.shape()
                .iter()
                .zip(first.shape())
                .enumerate()
                .all(|(i, (a, b))| i == axis || a == b);
        if !ok {
            return Err(TensorError::ShapeMismatch {
                op: "cat",
                expected: format!("{:?} except on axis {axis}", first.shape()),
                found: x.shape().to_vec(),
            });
        }
        shape[axis] += x.shape()[axis];
    }
    // Copy in blocks: outer = product of sizes before axis, inner block = axis*rest.
    let outer: usize = shape[..axis].iter().product();
    let rest: usize = shape[axis + 1..].iter().product();
    let mut segments = Vec::with_capacity(outer * xs.len());
    for o in 0..outer {
        for x in xs {
            let blk = x.shape()[axis] * rest;
            segments.push(&x.data()[o * blk..(o + 1) * blk]);
        }
    }
    Tensor::new(&shape, crate::tensor::concat_segments(&segments))
}

/// The slice `start..start+len` along `axis`, copied.
pub fn narrow(x: &Tensor, axis: usize, start: usize, len: usize) -> Result<Tensor> {
    let size = x.dim(axis)?;
    // checked_add: start and len come from callers and must not wrap around.
    let fits = matches!(start.checked_add(len), Some(end) if end <= size);
    if !fits {
        return Err(TensorError::Invalid {
            op: "narrow",
            msg: format!(
                "range {start}..{} beyond size {size} of axis {axis} in {:?}",
                start.saturating_add(len),
                x.shape()
            ),
        });
    }
    let shape = x.shape();
    let outer: usize = shape[..axis].iter().product();
    let rest: usize = shape[axis + 1..].iter().product();
    let mut out_shape = shape.to_vec();
    out_shape[axis] = len;
    let segments: Vec<&[f32]> = (0..outer)
        .map(|o| {
            let base = (o * size + start) * rest;
            &x.data()[base..base + len * rest]
        })
        .collect();
    Tensor::new(&out_shape, crate::tensor::concat_segments(&segments))
}

/// Splits along `axis` into pieces of the given sizes (`torch.split` with a list).
pub fn split(x: &Tensor, sizes: &[usize], axis: usize) -> Result<Vec<Tensor>> {
    let total = sizes.iter().try_fold(0usize, |a, &b| a.checked_add(b));
    if total != Some(x.dim(axis)?) {
        return Err(TensorError::Invalid {
            op: "split",
            msg: format!(
                "sizes {sizes:?} do not sum to axis {axis} of {:?}",
                x.shape()
            ),
        });
    }
    let mut start = 0;
    sizes
        .iter()
        .map(|&len| {
            let t = narrow(x, axis, start, len);
            start += len;
            t
        })
        .collect()
}

/// Splits into `n` equal chunks along `axis` (`torch.chunk` when the size divides).
pub fn chunk(x: &Tensor, n: usize, axis: usize) -> Result<Vec<Tensor>> {
    let size = x.dim(axis)?;
    if n == 0 || size % n != 0 {
        return Err(TensorError::Invalid {
            op: "chunk",
            msg: format!(
                "axis {axis} of {:?} does not split into {n} equal chunks",
                x.shape()
            ),
        });
    }
    split(x, &vec![size / n; n], axis)
}

/// `torch.roll`: element i moves to (i + shift) mod size, per axis; shifts may be negative.
pub fn roll(x: &Tensor, shifts: &[isize], axes: &[usize]) -> Result<Tensor> {
    if shifts.len() != axes.len() {
        return Err(TensorError::Invalid {
            op: "roll",
            msg: format!("{} shifts for {} axes", shifts.len(), axes.len()),
        });
    }
    let mut cur = x.clone();
    for (&s, &axis) in shifts.iter().zip(axes) {
        let size = cur.dim(axis)? as isize;
        if size == 0 {
            continue;
        }
        let s = s.rem_euclid(size);
        if s == 0 {
            continue;
        }
        // out[i] = in[(i - s) mod size]: the last s elements come first.
        let v = cur.view();
        let tail = v.slice_axis(Axis(axis), Slice::from((size - s)..));
        let head = v.slice_axis(Axis(axis), Slice::from(..(size - s)));
        let joined =
            ndarray::concatenate(Axis(axis), &[tail, head]).map_err(|e| TensorError::Invalid {
                op: "roll",
                msg: e.to_string(),
            })?;
        cur = Tensor::from_array(joined.view());
    }
    Ok(cur)
}

/// Replicate padding of the last two axes (`F.pad(x, [left, right, top, bottom], "replicate")`).
pub fn pad_replicate2d(
    x: &Tensor,
    left: usize,
    right: usize,
    top: usize,
    bottom: usize,
) -> Result<Tensor> {
    let r = x.rank();
    if r < 2 || x.shape()[r - 1] == 0 || x.shape()[r - 2] == 0 {
        return Err(TensorError::Invalid {
            op: "pad_replicate2d",
            msg: format!("needs non-empty last two axes, found {:?}", x.shape()),
        });
    }
    let (h, w) = (x.shape()[r - 2], x.shape()[r - 1]);
    let (oh, ow) = (h + top + bottom, w + left + right);
    let planes = x.len() / (h * w);
    let mut shape = x.shape().to_vec();
    shape[r - 2] = oh;
    shape[r - 1] = ow;
    let mut data = vec![0.0; planes * oh * ow];
    for p in 0..planes {
        let src = &x.data()[p * h * w..(p + 1) * h * w];
        let dst = &mut data[p * oh * ow..(p + 1) * oh * ow];
        for y in 0..oh {
            let sy = y.saturating_sub(top).min(h - 1);
            for xx in 0..ow {
                let sx = xx.saturating_sub(left).min(w - 1);
                dst[y * ow + xx] = src[sy * w + sx];
            }
        }
    }
    Tensor::new(&shape, data)
}

/// Zero padding of the last two axes.
pub fn pad_zeros2d(
    x: &Tensor,
    left: usize,
    right: usize,
    top: usize,
    bottom: usize,
) -> Result<Tensor> {
    let r = x.rank();
    if r < 2 {
        return Err(TensorError::Rank {
            op: "pad_zeros2d",
            expected: 2,
            found: x.shape().to_vec(),
        });
    }
    let (h, w) = (x.shape()[r - 2], x.shape()[r - 1]);
    let (oh, ow) = (h + top + bottom, w + left + right);
    // Counted from the leading axes, not len / (h * w), so an empty input plane still
    // pads to a plane of zeros.
    let planes: usize = x.shape()[..r - 2].iter().product();
    let mut shape = x.shape().to_vec();
    shape[r - 2] = oh;
    shape[r - 1] = ow;
    let mut data = vec![0.0; planes * oh * ow];
    for p in 0..planes {
        for y in 0..h {
            let s = &x.data()[p * h * w + y * w..p * h * w + (y + 1) * w];
            let d0 = p * oh * ow + (y + top) * ow + left;
            data[d0..d0 + w].copy_from_slice(s);
        }
    }
    Tensor::new(&shape, data)
}

/// Crops the last two axes to rows `top..top+h`, columns `left..left+w`.
pub fn crop2d(x: &Tensor, top: usize, left: usize, h: usize, w: usize) -> Result<Tensor> {
    let r = x.rank();
    if r < 2 {
        return Err(TensorError::Rank {
            op: "crop2d",
            expected: 2,
            found: x.shape().to_vec(),
        });
    }
    let y = narrow(x, r - 2, top, h)?;
    narrow(&y, r - 1, left, w)
}

/// `f(dst[i], src[2 i])` for every i of `dst` (`src` holds at least 2 len - 1 values):
/// through pairs of `src`, which the compiler splits with vector shuffles where an indexed
/// stride-2 loop stays scalar, the last value alone when its pair would end past `src`.
#[inline(always)]
pub fn every_second(dst: &mut [f32], src: &[f32], mut f: impl FnMut(&mut f32, f32)) {
    let pairs = (src.len() / 2).min(dst.len());
    for (d, p) in dst.iter_mut().zip(src.chunks_exact(2)) {
        f(d, p[0]);
    }
    if pairs < dst.len() {
        f(&mut dst[pairs], src[2 * pairs]);
    }
}
