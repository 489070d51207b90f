//! Pooling: avg_pool2d (torch semantics, floor mode) and 1x1 adaptive pools.

use crate::{Result, Tensor, TensorError};
use rayon::prelude::*;

/// Parameters of a 2-D average pool, in (height, width) order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pool2d {
    pub kernel: (usize, usize),
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub count_include_pad: bool,
}

impl Pool2d {
    /// `F.avg_pool2d(x, k, stride=s, padding=p)` (torch's default count_include_pad=True).
    pub fn square(k: usize, s: usize, p: usize) -> Self {
        Self {
            kernel: (k, k),
            stride: (s, s),
            padding: (p, p),
            count_include_pad: true,
        }
    }

    fn out_len(op: &'static str, n: usize, k: usize, s: usize, p: usize) -> Result<usize> {
        if s == 0 || k == 0 || n + 2 * p < k || p * 2 > k {
            return Err(TensorError::Invalid {
                op,
                msg: format!("kernel {k}, stride {s}, padding {p} do not fit an axis of {n}"),
            });
        }
        Ok((n + 2 * p - k) / s + 1)
    }
}

/// Average pool over the last two axes of an N,C,H,W tensor.
pub fn avg_pool2d(x: &Tensor, p: Pool2d) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4("avg_pool2d")?;
    let oh = Pool2d::out_len("avg_pool2d", h, p.kernel.0, p.stride.0, p.padding.0)?;
    let ow = Pool2d::out_len("avg_pool2d", w, p.kernel.1, p.stride.1, p.padding.1)?;
    let mut out = Tensor::for_overwrite(&[n, c, oh, ow]);
    let src = x.data();
    // Per output column: the padded window [x0, x1) and its clipped part [cx0, cx1).
    let cols: Vec<(isize, isize, usize, usize)> = (0..ow)
        .map(|ox| {
            let x0 = (ox * p.stride.1) as isize - p.padding.1 as isize;
            let x1 = (x0 + p.kernel.1 as isize).min((w + p.padding.1) as isize);
            (x0, x1, x0.max(0) as usize, (x1.max(0) as usize).min(w))
        })
        .collect();
    // Outputs whose whole window lies inside the row: x0 >= 0 and x0 + kernel <= w.
    let inside =
        |&(x0, _, _, _): &(isize, isize, usize, usize)| x0 >= 0 && x0 as usize + p.kernel.1 <= w;
    let lo = cols.iter().position(inside).unwrap_or(ow);
    let hi = lo + cols[lo..].iter().take_while(|c| inside(c)).count();
    // Each output column's window width: padded or clipped, as the divisor counts it.
    let col_widths: Vec<f32> = cols
        .iter()
        .map(|&(x0, x1, cx0, cx1)| {
            if p.count_include_pad {
                (x1 - x0) as f32
            } else {
                (cx1 - cx0) as f32
            }
        })
        .collect();
    let sx = p.stride.1;
    // Columns of one phase of a row in `phased` (see below).
    let pl = w.div_ceil(sx);
    out.data_mut()
        .par_chunks_mut(oh * ow)
        .enumerate()
        .for_each_init(Vec::new, |phased: &mut Vec<f32>, (plane, dst)| {
            let s = &src[plane * h * w..(plane + 1) * h * w];
            // With a column stride, the inside windows' reads at stride `sx` are
            // gathers the compiler leaves scalar (a 3x3 stride-2 pool2x was 2.2% of
            // IGEV-Stereo's GRU loop). So each row is first split into its `sx` column
            // phases (phase r holds columns r, r + sx, ...): every dx then adds one
            // contiguous run, in the same order, so the sums are the same bits.
            // (A zero-width map has no columns to split.)
            if sx > 1 && w > 0 {
                phased.resize(h * sx * pl, 0.0);
                for (srow, prow) in s.chunks_exact(w).zip(phased.chunks_exact_mut(sx * pl)) {
                    if sx == 2 {
                        // Through pairs (the step_by loop below stays scalar).
                        let (even, odd) = prow.split_at_mut(pl);
                        super::every_second(even, srow, |d, v| *d = v);
                        super::every_second(&mut odd[..w / 2], &srow[1..], |d, v| *d = v);
                        continue;
                    }
                    for (r, phase) in prow.chunks_exact_mut(pl).enumerate() {
                        for (d, &v) in phase.iter_mut().zip(srow.iter().skip(r).step_by(sx)) {
                            *d = v;
                        }
                    }
                }
            }
            for oy in 0..oh {
                let y0 = (oy * p.stride.0) as isize - p.padding.0 as isize;
                let y1 = (y0 + p.kernel.0 as isize).min((h + p.padding.0) as isize);
                let (cy0, cy1) = (y0.max(0) as usize, (y1.max(0) as usize).min(h));
                let row = &mut dst[oy * ow..(oy + 1) * ow];
                row.fill(0.0);
                // Each output's window summed row by row, left to right (the order of a
                // loop per output), with the loop over outputs innermost.
                for yy in cy0..cy1 {
                    let srow = &s[yy * w..(yy + 1) * w];
                    for dx in 0..p.kernel.1 {
                        // Inside [lo, hi) every window lies in the row: no checks.
                        let (head, rest) = row.split_at_mut(lo);
                        let (mid, tail) = rest.split_at_mut(hi - lo);
                        if !mid.is_empty() {
                            let off = lo * sx + dx - p.padding.1;
                            let run = if sx > 1 {
                                let at = yy * sx * pl + (off % sx) * pl + off / sx;
                                &phased[at..at + mid.len()]
                            } else {
                                &srow[off..off + mid.len()]
                            };
                            for (sum, &v) in mid.iter_mut().zip(run) {
                                *sum += v;
                            }
                        }
                        let edges = head
                            .iter_mut()
                            .zip(&cols)
                            .chain(tail.iter_mut().zip(&cols[hi..]));
                        for (sum, &(x0, _, cx0, cx1)) in edges {
                            let xx = x0 + dx as isize;
                            if xx >= cx0 as isize && xx < cx1 as isize {
                                *sum += srow[xx as usize];
                            }
                        }
                    }
                }
                // The window's height times its width, as f32 products of small integers
                // (exact, so the same divisors as the integer product's).
                let rows_in = if p.count_include_pad {
                    (y1 - y0) as f32
                } else {
                    (cy1 - cy0) as f32
                };
                for (v, &cw) in row.iter_mut().zip(&col_widths) {
                    *v /= rows_in * cw;
                }
            }
        });
    Ok(out)
}

/// `nn.AdaptiveAvgPool2d(1)`: mean of each plane, shape [N, C, 1, 1]. Accumulated in f64:
/// planes reach ~10^5 elements at full resolution, where an f32 running sum loses digits.
pub fn adaptive_avg_pool1(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4("adaptive_avg_pool1")?;
    let hw = h * w;
    let data = (0..n * c)
        .map(|p| {
            let s: f64 = x.data()[p * hw..(p + 1) * hw]
                .iter()
                .map(|&v| v as f64)
                .sum();
            (s / hw as f64) as f32
        })
        .collect();
    Tensor::new(&[n, c, 1, 1], data)
}

/// `nn.AdaptiveMaxPool2d(1)`: max of each plane, shape [N, C, 1, 1]. A NaN in the plane
/// gives NaN, as in torch (`f32::max` alone would skip it and hide the NaN).
pub fn adaptive_max_pool1(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4("adaptive_max_pool1")?;
    let hw = h * w;
    let data = (0..n * c)
        .map(|p| {
            x.data()[p * hw..(p + 1) * hw]
                .iter()
                .copied()
                .fold(f32::NEG_INFINITY, |m, v| {
                    if m.is_nan() || v.is_nan() {
                        f32::NAN
                    } else {
                        m.max(v)
                    }
                })
        })
        .collect();
    Tensor::new(&[n, c, 1, 1], data)
}
