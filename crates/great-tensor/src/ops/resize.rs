//! Resizing of the last two axes: nearest, bilinear (align_corners=True) and antialiased
//! bilinear (align_corners=False, antialias=True), torch semantics.

use crate::{Result, Tensor, TensorError};
use rayon::prelude::*;

fn plane_dims(
    op: &'static str,
    x: &Tensor,
    oh: usize,
    ow: usize,
) -> Result<(usize, usize, usize, Vec<usize>)> {
    let r = x.rank();
    if r < 3 {
        return Err(TensorError::Rank {
            op,
            expected: 4,
            found: x.shape().to_vec(),
        });
    }
    let (h, w) = (x.shape()[r - 2], x.shape()[r - 1]);
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        return Err(TensorError::Invalid {
            op,
            msg: format!("cannot resize {:?} to {oh}x{ow}", x.shape()),
        });
    }
    let mut shape = x.shape().to_vec();
    shape[r - 2] = oh;
    shape[r - 1] = ow;
    Ok((h, w, x.len() / (h * w), shape))
}

/// `F.interpolate(x, (oh, ow), mode="nearest")`: source index floor(dst * in / out).
pub fn interpolate_nearest(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (h, w, _planes, shape) = plane_dims("interpolate_nearest", x, oh, ow)?;
    let sy = h as f32 / oh as f32;
    let sx = w as f32 / ow as f32;
    let ys: Vec<usize> = (0..oh)
        .map(|o| ((o as f32 * sy).floor() as usize).min(h - 1))
        .collect();
    let xs: Vec<usize> = (0..ow)
        .map(|o| ((o as f32 * sx).floor() as usize).min(w - 1))
        .collect();
    let mut out = Tensor::for_overwrite(&shape);
    out.data_mut()
        .par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(p, dst)| {
            let s = &x.data()[p * h * w..(p + 1) * h * w];
            for (oy, &iy) in ys.iter().enumerate() {
                for (ox, &ix) in xs.iter().enumerate() {
                    dst[oy * ow + ox] = s[iy * w + ix];
                }
            }
        });
    Ok(out)
}

/// Lower index, upper index and weight of the upper one, per output index, for
/// align_corners=True.
///
/// The source coordinate `o * (n_in - 1) / (n_out - 1)` is formed in f64 and only the
/// final weight is rounded to f32. torch's float32 kernel forms it in f32, whose rounding
/// (|src| * 2^-24) moves the weight by ~5e-6 at the 1/8-resolution widths of a 384x1248 input
/// (src up to ~150) — several times the f32 error of the blend itself. Doing it in f64 costs
/// nothing (the taps are computed once per axis) and keeps the op within a few ulps of the
/// float64 truth.
fn ac_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = if n_out > 1 {
        (n_in - 1) as f64 / (n_out - 1) as f64
    } else {
        0.0
    };
    (0..n_out)
        .map(|o| {
            let src = scale * o as f64;
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

/// `F.interpolate(x, (oh, ow), mode="bilinear", align_corners=True)`.
pub fn interpolate_bilinear_ac(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    interpolate_bilinear_ac_rows(x, oh, ow, 0, oh)
}

/// Rows `r0 .. r1` of [`interpolate_bilinear_ac`]`(x, oh, ow)`, each computed as there (the
/// same bits): for a consumer that works on a band of rows of the output at a time.
///
/// # Shapes
/// `[.., H, W] -> [.., r1 - r0, ow]`
pub fn interpolate_bilinear_ac_rows(
    x: &Tensor,
    oh: usize,
    ow: usize,
    r0: usize,
    r1: usize,
) -> Result<Tensor> {
    let op = "interpolate_bilinear";
    let (h, w, _planes, mut shape) = plane_dims(op, x, oh, ow)?;
    if r0 >= r1 || r1 > oh {
        return Err(TensorError::Invalid {
            op,
            msg: format!("rows {r0}..{r1} of an output {oh} rows high"),
        });
    }
    let ty = &ac_taps(h, oh)[r0..r1];
    let tx = ac_taps(w, ow);
    let bh = r1 - r0;
    let rank = shape.len();
    shape[rank - 2] = bh;
    // Source rows some output row reads (all of them when upsampling).
    let mut needed = vec![false; h];
    for &(y0, y1, _) in ty {
        needed[y0] = true;
        needed[y1] = true;
    }
    let mut out = Tensor::for_overwrite(&shape);
    out.data_mut()
        .par_chunks_mut(bh * ow)
        .enumerate()
        .for_each_init(Vec::new, |rows, (p, dst)| {
            let s = &x.data()[p * h * w..(p + 1) * h * w];
            // Each source row's horizontal blend once (every output row reads two of
            // them), then the vertical blend of two rows, which vectorises: the same
            // operations as blending per output, so the same bits.
            rows.clear();
            rows.resize(h * ow, 0.0);
            for y in (0..h).filter(|&y| needed[y]) {
                let r = &s[y * w..(y + 1) * w];
                for (d, &(x0, x1, lx)) in rows[y * ow..(y + 1) * ow].iter_mut().zip(&tx) {
                    *d = (1.0 - lx) * r[x0] + lx * r[x1];
                }
            }
            for (oy, &(y0, y1, ly)) in ty.iter().enumerate() {
                let hy = 1.0 - ly;
                let (a, b) = (&rows[y0 * ow..(y0 + 1) * ow], &rows[y1 * ow..(y1 + 1) * ow]);
                for ((d, &u), &v) in dst[oy * ow..(oy + 1) * ow].iter_mut().zip(a).zip(b) {
                    *d = hy * u + ly * v;
                }
            }
        });
    Ok(out)
}

/// One output position's taps of an antialiased linear filter: the first source index and
/// the normalised weights.
struct AaTaps {
    first: usize,
    weights: Vec<f32>,
}

/// torch's `_compute_indices_weights_aa` for the triangle filter: output i is centred at
/// `scale * (i + 0.5)` in the source (scale = in / out), the filter is stretched by `scale`
/// when shrinking (so every source pixel contributes: antialiasing), and the weights of each
/// output are normalised to sum to 1. Computed in f64, stored in f32.
fn aa_taps(input: usize, output: usize) -> Vec<AaTaps> {
    let scale = input as f64 / output as f64;
    let (support, inv) = if scale >= 1.0 {
        (scale, 1.0 / scale)
    } else {
        (1.0, 1.0)
    };
    (0..output)
        .map(|i| {
            let center = scale * (i as f64 + 0.5);
            // torch truncates towards zero here (the values are positive).
            let lo = ((center - support + 0.5) as isize).max(0) as usize;
            let hi = ((center + support + 0.5) as usize).min(input);
            let raw: Vec<f64> = (lo..hi)
                .map(|j| {
                    let x = (j as f64 - center + 0.5) * inv;
                    (1.0 - x.abs()).max(0.0)
                })
                .collect();
            let total: f64 = raw.iter().sum();
            AaTaps {
                first: lo,
                weights: raw
                    .iter()
                    .map(|w| if total > 0.0 { (w / total) as f32 } else { 0.0 })
                    .collect(),
            }
        })
        .collect()
}

/// `F.interpolate(x, (oh, ow), mode="bilinear", align_corners=False, antialias=True)`:
/// the resampling of `--scale` (images shrunk without aliasing, disparities resized back).
/// Separable: each plane's rows are filtered along the width first, then the columns along
/// the height, as torch's CPU kernel does.
pub fn resize_antialiased(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (h, w, _planes, shape) = plane_dims("resize_antialiased", x, oh, ow)?;
    let tx = aa_taps(w, ow);
    let ty = aa_taps(h, oh);
    let mut out = Tensor::for_overwrite(&shape);
    out.data_mut()
        .par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(p, dst)| {
            let s = &x.data()[p * h * w..(p + 1) * h * w];
            let mut rows = vec![0f32; h * ow];
            for y in 0..h {
                let r = &s[y * w..(y + 1) * w];
                for (d, t) in rows[y * ow..(y + 1) * ow].iter_mut().zip(&tx) {
                    *d = t
                        .weights
                        .iter()
                        .zip(&r[t.first..])
                        .map(|(&wt, &v)| wt * v)
                        .sum();
                }
            }
            for (oy, t) in ty.iter().enumerate() {
                let d = &mut dst[oy * ow..(oy + 1) * ow];
                d.fill(0.0);
                for (k, &wt) in t.weights.iter().enumerate() {
                    let src = &rows[(t.first + k) * ow..(t.first + k + 1) * ow];
                    for (o, &v) in d.iter_mut().zip(src) {
                        *o += wt * v;
                    }
                }
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_of_the_bilinear_upsampling_are_the_whole_maps_rows_bit_for_bit() {
        let x = Tensor::from_fn(&[1, 3, 7, 9], |i| ((i * 37) % 101) as f32 * 0.013 - 0.6);
        let whole = interpolate_bilinear_ac(&x, 27, 35).unwrap();
        for (r0, r1) in [(0, 27), (0, 5), (4, 16), (13, 27), (26, 27)] {
            let band = interpolate_bilinear_ac_rows(&x, 27, 35, r0, r1).unwrap();
            assert_eq!(band.shape(), &[1, 3, r1 - r0, 35]);
            let want = crate::ops::narrow(&whole, 2, r0, r1 - r0).unwrap();
            let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert!(bits(&band) == bits(&want), "rows {r0}..{r1}");
        }
        assert!(interpolate_bilinear_ac_rows(&x, 27, 35, 5, 5).is_err());
        assert!(interpolate_bilinear_ac_rows(&x, 27, 35, 20, 28).is_err());
    }
}
