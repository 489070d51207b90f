//! `F.unfold` / `F.fold` for square kernels with zero padding.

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
