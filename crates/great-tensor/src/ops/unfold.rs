//! `F.unfold` / `F.fold` for square kernels with zero padding.

use super::SendPtr;
use crate::{Result, Tensor, TensorError};
use rayon::prelude::*;

fn out_len(op: &'static str, n: usize, k: usize, pad: usize, stride: usize) -> Result<usize> {
    if k == 0 || stride == 0 || n + 2 * pad < k {
        return Err(TensorError::Invalid {
            op,
            msg: format!("kernel {k}, padding {pad}, stride {stride} do not fit an axis of {n}"),
        });
    }
    Ok((n + 2 * pad - k) / stride + 1)
}

/// [N, C, H, W] -> [N, C*k*k, L]: column l = (oy, ox) holds the k x k patch, channel-major
/// (c, ky, kx), zeros where the patch leaves the image.
pub fn unfold(x: &Tensor, k: usize, pad: usize, stride: usize) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4("unfold")?;
    let oh = out_len("unfold", h, k, pad, stride)?;
    let ow = out_len("unfold", w, k, pad, stride)?;
    let l = oh * ow;
    let mut out = Tensor::zeros(&[n, c * k * k, l]);
    let src = x.data();
    // One (image, channel) plane per work item: its k*k rows of the output are its own.
    out.data_mut()
        .par_chunks_mut((k * k * l).max(1))
        .enumerate()
        .for_each(|(plane, rows)| {
            let s = &src[plane * h * w..(plane + 1) * h * w];
            for ky in 0..k {
                for kx in 0..k {
                    let row = ky * k + kx;
                    let d = &mut rows[row * l..(row + 1) * l];
                    for oy in 0..oh {
                        let iy = (oy * stride + ky) as isize - pad as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        for ox in 0..ow {
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if ix >= 0 && ix < w as isize {
                                d[oy * ow + ox] = s[iy as usize * w + ix as usize];
                            }
                        }
                    }
                }
            }
        });
    Ok(out)
}

/// [N, C*k*k, L] -> [N, C, H, W]: the adjoint of [`unfold`]; overlapping entries are summed,
/// not averaged (as `F.fold`).
pub fn fold(
    cols: &Tensor,
    h: usize,
    w: usize,
    k: usize,
    pad: usize,
    stride: usize,
) -> Result<Tensor> {
    let (n, ckk, l) = match cols.shape() {
        &[n, ckk, l] => (n, ckk, l),
        s => {
            return Err(TensorError::Rank {
                op: "fold",
                expected: 3,
                found: s.to_vec(),
            })
        }
    };
    let oh = out_len("fold", h, k, pad, stride)?;
    let ow = out_len("fold", w, k, pad, stride)?;
    if ckk % (k * k) != 0 || l != oh * ow {
        return Err(TensorError::ShapeMismatch {
            op: "fold",
            expected: format!("[N, C*{}, {}]", k * k, oh * ow),
            found: cols.shape().to_vec(),
        });
    }
    let c = ckk / (k * k);
    let mut out = Tensor::zeros(&[n, c, h, w]);
    let src = cols.data();
    // One output plane per work item, summing its channel's k*k rows in the serial order.
    out.data_mut()
        .par_chunks_mut((h * w).max(1))
        .enumerate()
        .for_each(|(plane, d)| {
            for ky in 0..k {
                for kx in 0..k {
                    let row = (plane * k + ky) * k + kx;
                    let s = &src[row * l..(row + 1) * l];
                    for oy in 0..oh {
                        let iy = (oy * stride + ky) as isize - pad as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        for ox in 0..ow {
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if ix >= 0 && ix < w as isize {
                                d[iy as usize * w + ix as usize] += s[oy * ow + ox];
                            }
                        }
                    }
                }
            }
        });
    Ok(out)
}

/// [`unfold`] (stride 1) with each window laid out position-major: [N, C, H, W] ->
/// [N * L, k*k, C], element (p, j, c) = the unfold's (c * k*k + j, p). Outlook attention
/// multiplies every position's k*k x k*k weights by its windows' channels, which wants
/// this layout; building it directly skips the unfold's [N, C*k*k, L] and its permute
/// (two passes over C*k*k*L floats, each into fresh pages). The same values.
pub fn unfold_windows(x: &Tensor, k: usize, pad: usize) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4("unfold_windows")?;
    let oh = out_len("unfold_windows", h, k, pad, 1)?;
    let ow = out_len("unfold_windows", w, k, pad, 1)?;
    let kk = k * k;
    // The map channels-last, so each window tap is a contiguous run of C.
    let hwc = channels_last(x, (n, c, h, w));
    let mut out = Tensor::for_overwrite(&[n * oh * ow, kk, c]);
    out.data_mut()
        .par_chunks_mut((ow * kk * c).max(1))
        .enumerate()
        .for_each(|(row, d)| {
            let (img, oy) = (row / oh, row % oh);
            let src = &hwc[img * h * w * c..(img + 1) * h * w * c];
            for ox in 0..ow {
                for ky in 0..k {
                    let iy = (oy + ky) as isize - pad as isize;
                    for kx in 0..k {
                        let ix = (ox + kx) as isize - pad as isize;
                        let dst = &mut d[(ox * kk + ky * k + kx) * c..][..c];
                        if iy < 0 || iy >= h as isize || ix < 0 || ix >= w as isize {
                            dst.fill(0.0);
                        } else {
                            let at = (iy as usize * w + ix as usize) * c;
                            dst.copy_from_slice(&src[at..at + c]);
                        }
                    }
                }
            }
        });
    Ok(out)
}

/// [`fold`] (stride 1) of position-major windows: [N * L, k*k, C] as
/// [`unfold_windows`] lays them out -> [N, C, H, W]. Each output element sums its
/// windows' entries in [`fold`]'s order (tap row-major, from 0.0), so the same bits as
/// the permute and [`fold`] it replaces.
pub fn fold_windows(
    cols: &Tensor,
    n: usize,
    h: usize,
    w: usize,
    k: usize,
    pad: usize,
) -> Result<Tensor> {
    let oh = out_len("fold_windows", h, k, pad, 1)?;
    let ow = out_len("fold_windows", w, k, pad, 1)?;
    let kk = k * k;
    let c = match cols.shape() {
        &[l, j, c] if l == n * oh * ow && j == kk => c,
        s => {
            return Err(TensorError::ShapeMismatch {
                op: "fold_windows",
                expected: format!("[{}, {kk}, C]", n * oh * ow),
                found: s.to_vec(),
            })
        }
    };
    let src = cols.data();
    // Row by row of the output: its sums channels-last in a local buffer, then stored
    // into the C planes.
    let mut out = Tensor::for_overwrite(&[n, c, h, w]);
    let dst = SendPtr(out.data_mut().as_mut_ptr());
    (0..n * h)
        .into_par_iter()
        .for_each_init(Vec::new, |acc: &mut Vec<f32>, row| {
            let (img, iy) = (row / h, row % h);
            acc.clear();
            acc.resize(w * c, 0.0);
            for ky in 0..k {
                let oy = iy as isize + pad as isize - ky as isize;
                if oy < 0 || oy >= oh as isize {
                    continue;
                }
                for kx in 0..k {
                    let j = ky * k + kx;
                    for ix in 0..w {
                        let ox = ix as isize + pad as isize - kx as isize;
                        if ox < 0 || ox >= ow as isize {
                            continue;
                        }
                        let p = (img * oh + oy as usize) * ow + ox as usize;
                        let s = &src[(p * kk + j) * c..][..c];
                        for (a, &v) in acc[ix * c..(ix + 1) * c].iter_mut().zip(s) {
                            *a += v;
                        }
                    }
                }
            }
            for ci in 0..c {
                // SAFETY: row (img, ci, iy) of out belongs to this work item alone.
                let plane = unsafe {
                    std::slice::from_raw_parts_mut(dst.get().add(((img * c + ci) * h + iy) * w), w)
                };
                for (ix, v) in plane.iter_mut().enumerate() {
                    *v = acc[ix * c + ci];
                }
            }
        });
    Ok(out)
}

/// `x` of `[N, C, H, W]` -> its floats as [N, H, W, C].
fn channels_last(x: &Tensor, (n, c, h, w): (usize, usize, usize, usize)) -> Vec<f32> {
    let src = x.data();
    let mut out = vec![0f32; n * h * w * c];
    out.par_chunks_mut((w * c).max(1))
        .enumerate()
        .for_each(|(row, d)| {
            let (img, y) = (row / h, row % h);
            for ci in 0..c {
                let s = &src[((img * c + ci) * h + y) * w..][..w];
                for (x, &v) in s.iter().enumerate() {
                    d[x * c + ci] = v;
                }
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops;

    fn values(shape: &[usize], seed: u32) -> Tensor {
        let mut s = seed.wrapping_mul(2654435761) | 1;
        Tensor::from_fn(shape, |_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f32 / u32::MAX as f32) * 2.0 - 1.0
        })
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.data().iter().map(|v| v.to_bits()).collect()
    }

    /// unfold_windows is unfold then the permute to [N*L, k*k, C], and fold_windows the
    /// permute back then fold, bit for bit: odd sizes, windows wider than the map, a pad
    /// that shrinks the output, a -0.0 among the sums.
    #[test]
    fn windows_are_unfold_and_fold_permuted() {
        for &(n, c, h, w, k, pad) in &[
            (1, 3, 5, 7, 3, 1),
            (2, 4, 6, 5, 7, 3),
            (1, 2, 9, 4, 5, 1),
            (1, 1, 1, 1, 3, 1),
            (2, 5, 3, 8, 1, 0),
        ] {
            let x = values(&[n, c, h, w], (h * w + c) as u32);
            let (oh, ow) = (h + 2 * pad - k + 1, w + 2 * pad - k + 1);
            let (kk, l) = (k * k, oh * ow);
            let want = unfold(&x, k, pad, 1)
                .unwrap()
                .reshape(&[n, c, kk, l])
                .unwrap();
            let want = ops::permute(&want, &[0, 3, 2, 1])
                .unwrap()
                .reshape(&[n * l, kk, c])
                .unwrap();
            let got = unfold_windows(&x, k, pad).unwrap();
            assert_eq!(got.shape(), want.shape());
            assert_eq!(bits(&got), bits(&want), "unfold {n} {c} {h} {w} {k} {pad}");

            let mut cols = values(&[n * l, kk, c], (k * 31 + h) as u32);
            cols.data_mut()[0] = -0.0;
            let perm = ops::permute(
                &cols.clone().reshape(&[n, l, kk, c]).unwrap(),
                &[0, 3, 2, 1],
            )
            .unwrap()
            .reshape(&[n, c * kk, l])
            .unwrap();
            let want = fold(&perm, h, w, k, pad, 1).unwrap();
            let got = fold_windows(&cols, n, h, w, k, pad).unwrap();
            assert_eq!(got.shape(), want.shape());
            assert_eq!(bits(&got), bits(&want), "fold {n} {c} {h} {w} {k} {pad}");
        }
        let x = values(&[1, 2, 3, 3], 1);
        assert!(fold_windows(&x.clone().reshape(&[9, 2, 1]).unwrap(), 1, 3, 3, 3, 1).is_err());
        assert!(unfold_windows(&x, 9, 1).is_err());
    }
}
