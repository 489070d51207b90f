//! Plain loop versions of every kernel: the fallback and the test oracle.
//!
//! Each function takes the same arguments as its fast twin at the crate root and checks
//! shapes the same way, but computes every output element directly from the definition
//! (one f32 accumulator per element, summed in index order). Nothing here is tiled,
//! parallel or vectorised on purpose, so it is easy to read against the PyTorch docs.

use crate::geom::{self, ConvGeom, TransGeom};
use crate::{Conv2dParams, Conv3dParams, Result, Tensor};

/// Forward convolution of any rank up to 3 (2-D ones have depth 1).
fn conv_nd(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &ConvGeom) -> Vec<f32> {
    let [id, ih, iw] = g.i;
    let [kd, kh, kw] = g.k;
    let [od, oh, ow] = g.out;
    let (cg, og) = (g.cg(), g.og());
    let mut out = vec![0.0f32; g.n * g.o * g.out_plane()];
    let mut idx = 0;
    for n in 0..g.n {
        for o in 0..g.o {
            let grp = o / og;
            for z in 0..od {
                for y in 0..oh {
                    for xo in 0..ow {
                        let mut acc = 0.0f32;
                        for ci in 0..cg {
                            let c = grp * cg + ci;
                            for a in 0..kd {
                                let zi =
                                    (z * g.stride[0] + a * g.dil[0]) as isize - g.pad[0] as isize;
                                if zi < 0 || zi >= id as isize {
                                    continue;
                                }
                                for b in 0..kh {
                                    let yi = (y * g.stride[1] + b * g.dil[1]) as isize
                                        - g.pad[1] as isize;
                                    if yi < 0 || yi >= ih as isize {
                                        continue;
                                    }
                                    for e in 0..kw {
                                        let xi = (xo * g.stride[2] + e * g.dil[2]) as isize
                                            - g.pad[2] as isize;
                                        if xi < 0 || xi >= iw as isize {
                                            continue;
                                        }
                                        let xv = x[(((n * g.c + c) * id + zi as usize) * ih
                                            + yi as usize)
                                            * iw
                                            + xi as usize];
                                        let wv = w[(((o * cg + ci) * kd + a) * kh + b) * kw + e];
                                        acc += xv * wv;
                                    }
                                }
                            }
                        }
                        out[idx] = acc + bias.map_or(0.0, |b| b[o]);
                        idx += 1;
                    }
                }
            }
        }
    }
    out
}

/// See [`crate::conv2d`].
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&[f32]>, p: &Conv2dParams) -> Result<Tensor> {
    let g = geom::conv2d_geom(x, w, bias, p)?;
    let out = conv_nd(x.data(), w.data(), bias, &g);
    Tensor::new(&[g.n, g.o, g.out[1], g.out[2]], out)
}

/// See [`crate::conv3d`].
pub fn conv3d(x: &Tensor, w: &Tensor, bias: Option<&[f32]>, p: &Conv3dParams) -> Result<Tensor> {
    let g = geom::conv3d_geom(x, w, bias, p)?;
    let out = conv_nd(x.data(), w.data(), bias, &g);
    Tensor::new(&[g.n, g.o, g.out[0], g.out[1], g.out[2]], out)
}

/// Transposed convolution as the scatter PyTorch documents: every input element adds
/// `x * w` into the output at `i * s - p + k`. (The fast path gathers instead, so the
/// two are independent checks of each other.)
fn conv_transpose_nd(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &TransGeom) -> Vec<f32> {
    let [id, ih, iw] = g.i;
    let [kd, kh, kw] = g.k;
    let [od, oh, ow] = g.out;
    let plane = od * oh * ow;
    let mut out = vec![0.0f32; g.n * g.o * plane];
    for n in 0..g.n {
        for c in 0..g.c {
            for z in 0..id {
                for y in 0..ih {
                    for xi in 0..iw {
                        let xv = x[(((n * g.c + c) * id + z) * ih + y) * iw + xi];
                        for o in 0..g.o {
                            for a in 0..kd {
                                let zo = (z * g.stride[0] + a) as isize - g.pad[0] as isize;
                                if zo < 0 || zo >= od as isize {
                                    continue;
                                }
                                for b in 0..kh {
                                    let yo = (y * g.stride[1] + b) as isize - g.pad[1] as isize;
                                    if yo < 0 || yo >= oh as isize {
                                        continue;
                                    }
                                    for e in 0..kw {
                                        let xo =
                                            (xi * g.stride[2] + e) as isize - g.pad[2] as isize;
                                        if xo < 0 || xo >= ow as isize {
                                            continue;
                                        }
                                        let wv = w[(((c * g.o + o) * kd + a) * kh + b) * kw + e];
                                        out[(n * g.o + o) * plane
                                            + (zo as usize * oh + yo as usize) * ow
                                            + xo as usize] += xv * wv;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    if let Some(b) = bias {
        for (i, v) in out.iter_mut().enumerate() {
            *v += b[(i / plane) % g.o];
        }
    }
    out
}

/// See [`crate::conv_transpose2d`].
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize),
    padding: (usize, usize),
) -> Result<Tensor> {
    let g = geom::trans2d_geom(x, w, bias, stride, padding)?;
    let out = conv_transpose_nd(x.data(), w.data(), bias, &g);
    Tensor::new(&[g.n, g.o, g.out[1], g.out[2]], out)
}

/// See [`crate::conv_transpose3d`].
pub fn conv_transpose3d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&[f32]>,
    stride: (usize, usize, usize),
    padding: (usize, usize, usize),
) -> Result<Tensor> {
    let g = geom::trans3d_geom(x, w, bias, stride, padding)?;
    let out = conv_transpose_nd(x.data(), w.data(), bias, &g);
    Tensor::new(&[g.n, g.o, g.out[0], g.out[1], g.out[2]], out)
}

/// See [`crate::linear`].
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&[f32]>) -> Result<Tensor> {
    let (rows, inp, outn) = geom::linear_geom(x, w, bias)?;
    let (xd, wd) = (x.data(), w.data());
    let mut out = Vec::with_capacity(rows * outn);
    for r in 0..rows {
        for o in 0..outn {
            let mut acc = 0.0f32;
            for i in 0..inp {
                acc += xd[r * inp + i] * wd[o * inp + i];
            }
            out.push(acc + bias.map_or(0.0, |b| b[o]));
        }
    }
    let mut shape = x.shape().to_vec();
    *shape.last_mut().expect("rank >= 1") = outn;
    Tensor::new(&shape, out)
}

/// See [`crate::matmul`].
pub fn matmul(a: &Tensor, b: &Tensor, trans_b: bool) -> Result<Tensor> {
    let g = geom::matmul_geom(a, b, trans_b)?;
    let (ad, bd) = (a.data(), b.data());
    let mut out = Vec::with_capacity(g.batch * g.m * g.n);
    for bt in 0..g.batch {
        let a0 = if g.ba == 1 { 0 } else { bt * g.m * g.k };
        let b0 = if g.bb == 1 { 0 } else { bt * g.k * g.n };
        for i in 0..g.m {
            for j in 0..g.n {
                let mut acc = 0.0f32;
                for l in 0..g.k {
                    let bv = if trans_b {
                        bd[b0 + j * g.k + l]
                    } else {
                        bd[b0 + l * g.n + j]
                    };
                    acc += ad[a0 + i * g.k + l] * bv;
                }
                out.push(acc);
            }
        }
    }
    if g.rank2 {
        Tensor::new(&[g.m, g.n], out)
    } else {
        Tensor::new(&[g.batch, g.m, g.n], out)
    }
}

/// See [`crate::attention`].
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f32,
    mask: Option<&Tensor>,
    sink_eps: Option<f32>,
) -> Result<Tensor> {
    let g = geom::attention_geom(q, k, v, mask)?;
    let (qd, kd, vd) = (q.data(), k.data(), v.data());
    let mut out = vec![0.0f32; g.b * g.lq * g.dv];
    let mut s = vec![0.0f32; g.lk];
    for b in 0..g.b {
        for i in 0..g.lq {
            for (j, sj) in s.iter_mut().enumerate() {
                let mut acc = 0.0f32;
                for l in 0..g.d {
                    acc += qd[(b * g.lq + i) * g.d + l] * kd[(b * g.lk + j) * g.d + l];
                }
                *sj = acc * scale;
                if let Some(m) = mask {
                    *sj += m.data()[((b % g.masks) * g.lq + i) * g.lk + j];
                }
            }
            let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0f32;
            for sj in s.iter_mut() {
                *sj = (*sj - max).exp();
                sum += *sj;
            }
            for sj in s.iter_mut() {
                *sj /= sum;
            }
            if let Some(eps) = sink_eps {
                let mut sum2 = 0.0f32;
                for sj in s.iter_mut() {
                    *sj += eps;
                    sum2 += *sj;
                }
                for sj in s.iter_mut() {
                    *sj /= sum2;
                }
            }
            for e in 0..g.dv {
                let mut acc = 0.0f32;
                for (j, sj) in s.iter().enumerate() {
                    acc += sj * vd[(b * g.lk + j) * g.dv + e];
                }
                out[(b * g.lq + i) * g.dv + e] = acc;
            }
        }
    }
    Tensor::new(&[g.b, g.lq, g.dv], out)
}

/// Linear interpolation at pixel coordinate `x` of one row, with zero outside [0, W-1].
pub(crate) fn lerp_zero_padded(row: &[f32], x: f32) -> f32 {
    let w = row.len() as isize;
    let x0 = x.floor();
    let t = x - x0;
    // Coordinates far outside (or NaN) must not overflow the index arithmetic.
    if !(x0 >= -2.0 && x0 <= w as f32 + 1.0) {
        return if x.is_nan() { f32::NAN } else { 0.0 };
    }
    let i0 = x0 as isize;
    let at = |i: isize| {
        if i >= 0 && i < w {
            row[i as usize]
        } else {
            0.0
        }
    };
    (1.0 - t) * at(i0) + t * at(i0 + 1)
}

/// See [`crate::grid_sample_1d`].
pub fn grid_sample_1d(input: &Tensor, xs: &Tensor) -> Result<Tensor> {
    let (n, c, w, k) = geom::sample_geom(input, xs)?;
    let mut out = Vec::with_capacity(n * c * k);
    for b in 0..n {
        for ch in 0..c {
            let row = &input.data()[(b * c + ch) * w..(b * c + ch + 1) * w];
            for j in 0..k {
                out.push(lerp_zero_padded(row, xs.data()[b * k + j]));
            }
        }
    }
    Tensor::new(&[n, c, k], out)
}
