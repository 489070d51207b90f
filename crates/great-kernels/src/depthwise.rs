//! Depthwise 2-D convolution (groups == channels), one channel plane per work item.
//!
//! Stride 1, dilation 1 (the attention feed-forwards' 3x3 / 5x5 / 7x7 on 192 channels):
//! the plane is copied once into a zero-padded buffer, then every block of 32 outputs of a
//! row sums its taps in registers (the direct loop passed over the output row once per
//! tap: 49 loads and stores of each output for a 7x7). The taps are added in the direct
//! loop's order, starting from +0, and a padded tap adds an exact zero, so the values are
//! the direct loop's; no FMA, so every kernel level gives the same bits.

use crate::conv::valid_range;
use crate::geom::ConvGeom;
use crate::isa::Isa;
use rayon::prelude::*;

/// Outputs of a row summed together (four AVX2 registers, eight SSE2 ones).
const COLS: usize = 32;

thread_local! {
    /// Each worker's zero-padded input plane.
    static PADDED: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// out = depthwise conv of x (written, not read).
pub(crate) fn depthwise(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &ConvGeom, out: &mut [f32]) {
    depthwise_at(Isa::current(), x, w, bias, g, out)
}

pub(crate) fn depthwise_at(
    isa: Isa,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    if g.stride[1..] != [1, 1] || g.dil[1..] != [1, 1] {
        return depthwise_direct(x, w, bias, g, out);
    }
    let [_, ih, iw] = g.i;
    let [_, kh, kw] = g.k;
    let [_, oh, ow] = g.out;
    let (ph, pw) = (g.pad[1], g.pad[2]);
    // The padded plane covers every tap of every output: rows -ph .. oh - 1 + kh - ph.
    let (prow, pwid) = (oh + kh - 1, ow + kw - 1);
    out.par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(plane, op)| {
            let c = plane % g.c;
            let xp = &x[plane * ih * iw..(plane + 1) * ih * iw];
            let wk = &w[c * kh * kw..(c + 1) * kh * kw];
            let bv = bias.map(|b| b[c]);
            PADDED.with(|cell| {
                let mut buf = cell.borrow_mut();
                buf.clear();
                buf.resize(prow * pwid, 0.0);
                for r in 0..prow {
                    let yi = r as isize - ph as isize;
                    if yi < 0 || yi >= ih as isize {
                        continue;
                    }
                    // Input columns 0..iw land at pw.. of the padded row (clipped to it).
                    let src = &xp[yi as usize * iw..(yi as usize + 1) * iw];
                    let n = iw.min(pwid.saturating_sub(pw));
                    buf[r * pwid + pw..r * pwid + pw + n].copy_from_slice(&src[..n]);
                }
                let p = Plane {
                    x: &buf,
                    wid: pwid,
                    k: wk,
                    kh,
                    kw,
                    oh,
                    ow,
                    bias: bv,
                };
                match isa.min(Isa::detected()) {
                    // SAFETY: the level is one the CPU has.
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx512 => unsafe { x86::avx512(&p, op) },
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx2Fma => unsafe { x86::avx2(&p, op) },
                    _ => plane_body(&p, op),
                }
            });
        });
}

/// One zero-padded input plane ([oh + kh - 1, wid]) and its channel's kernel.
pub(crate) struct Plane<'a> {
    x: &'a [f32],
    wid: usize,
    k: &'a [f32],
    kh: usize,
    kw: usize,
    oh: usize,
    ow: usize,
    bias: Option<f32>,
}

#[inline(always)]
fn plane_body(p: &Plane<'_>, op: &mut [f32]) {
    for y in 0..p.oh {
        let orow = &mut op[y * p.ow..(y + 1) * p.ow];
        // Blocks of COLS; the last one ends at the row's end, overlapping the one before
        // (those outputs are recomputed in the same order: the same values). Only a row
        // narrower than a block takes the scalar loop.
        let blocks = p.ow / COLS;
        let last = (blocks > 0 && !p.ow.is_multiple_of(COLS)).then(|| p.ow - COLS);
        let x0s = (0..blocks).map(|i| i * COLS).chain(last);
        let scalar_from = if blocks > 0 { p.ow } else { 0 };
        for x0 in x0s {
            let mut acc = [0.0f32; COLS];
            for b in 0..p.kh {
                let row = &p.x[(y + b) * p.wid + x0..];
                for e in 0..p.kw {
                    let wv = p.k[b * p.kw + e];
                    let src: &[f32; COLS] = row[e..e + COLS].try_into().expect("COLS taps");
                    for (a, &v) in acc.iter_mut().zip(src) {
                        *a += v * wv;
                    }
                }
            }
            let dst = &mut orow[x0..x0 + COLS];
            match p.bias {
                Some(bv) => dst.iter_mut().zip(&acc).for_each(|(d, &a)| *d = a + bv),
                None => dst.copy_from_slice(&acc),
            }
        }
        for (xo, o) in orow.iter_mut().enumerate().skip(scalar_from) {
            let mut a = 0.0f32;
            for b in 0..p.kh {
                let row = &p.x[(y + b) * p.wid + xo..][..p.kw];
                for (&v, &wv) in row.iter().zip(&p.k[b * p.kw..(b + 1) * p.kw]) {
                    a += v * wv;
                }
            }
            *o = match p.bias {
                Some(bv) => a + bv,
                None => a,
            };
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Plane;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2(p: &Plane<'_>, op: &mut [f32]) {
        super::plane_body(p, op)
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512(p: &Plane<'_>, op: &mut [f32]) {
        super::plane_body(p, op)
    }
}

/// The direct loop for any stride and dilation: one pass over an output row per tap.
pub(crate) fn depthwise_direct(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &ConvGeom,
    out: &mut [f32],
) {
    let [_, ih, iw] = g.i;
    let [_, kh, kw] = g.k;
    let [_, oh, ow] = g.out;
    let (sh, sw) = (g.stride[1], g.stride[2]);
    let (ph, pw) = (g.pad[1] as isize, g.pad[2] as isize);
    let (dh, dw) = (g.dil[1] as isize, g.dil[2] as isize);
    out.par_chunks_mut(oh * ow)
        .enumerate()
        .for_each(|(plane, op)| {
            let c = plane % g.c;
            let xp = &x[plane * ih * iw..(plane + 1) * ih * iw];
            let wk = &w[c * kh * kw..(c + 1) * kh * kw];
            op.fill(0.0);
            for y in 0..oh {
                let orow = &mut op[y * ow..(y + 1) * ow];
                for b in 0..kh {
                    let yi = (y * sh) as isize + b as isize * dh - ph;
                    if yi < 0 || yi >= ih as isize {
                        continue;
                    }
                    let xrow = &xp[yi as usize * iw..(yi as usize + 1) * iw];
                    for e in 0..kw {
                        let wv = wk[b * kw + e];
                        let off = e as isize * dw - pw;
                        let (lo, hi) = valid_range(off, sw, iw, ow);
                        if lo >= hi {
                            continue;
                        }
                        if sw == 1 {
                            let start = (lo as isize + off) as usize;
                            let src = &xrow[start..start + (hi - lo)];
                            for (o, &xv) in orow[lo..hi].iter_mut().zip(src) {
                                *o += xv * wv;
                            }
                        } else if sw == 2 {
                            // MobileNetV2's stride-2 depthwise convs: the same products,
                            // in vector code.
                            let start = (lo as isize * 2 + off) as usize;
                            great_tensor::ops::every_second(
                                &mut orow[lo..hi],
                                &xrow[start..],
                                |o, x| *o += x * wv,
                            );
                        } else {
                            for (ox, o) in orow[lo..hi].iter_mut().enumerate() {
                                let xi = ((ox + lo) * sw) as isize + off;
                                *o += xrow[xi as usize] * wv;
                            }
                        }
                    }
                }
            }
            if let Some(bs) = bias {
                let bv = bs[c];
                for v in op.iter_mut() {
                    *v += bv;
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::conv2d_geom;
    use crate::Conv2dParams;
    use great_tensor::testing::Rng;

    /// The direct loop at stride 2 (and 3) is the per-output sum over the taps in (row,
    /// column) order, then the bias, bit for bit: odd and even widths, padded or not, so
    /// that the pairs path and its last lone input are both taken.
    #[test]
    fn strided_direct_loop_is_the_per_output_sum() {
        let mut rng = Rng::new(32);
        let (c, h) = (3, 7);
        // (width, kernel, stride, padding)
        for (w, k, s, pd) in [(41, 3, 2, 1), (40, 3, 2, 1), (37, 5, 2, 2), (30, 3, 2, 0)]
            .into_iter()
            .chain([(29, 3, 3, 1)])
        {
            let x = rng.tensor(&[1, c, h, w]);
            let wt = rng.tensor(&[c, 1, k, k]);
            let b: Vec<f32> = (0..c).map(|_| rng.uniform()).collect();
            let p = Conv2dParams::hw((s, s), (pd, pd)).groups(c);
            let g = conv2d_geom(&x, &wt, Some(&b), &p).unwrap();
            let (oh, ow) = (g.out[1], g.out[2]);
            let mut got = vec![f32::NAN; c * oh * ow];
            depthwise_direct(x.data(), wt.data(), Some(&b), &g, &mut got);
            for (ch, &bias) in b.iter().enumerate() {
                for y in 0..oh {
                    for xo in 0..ow {
                        let mut want = 0.0f32;
                        for bb in 0..k {
                            for e in 0..k {
                                let yi = (y * s + bb) as isize - pd as isize;
                                let xi = (xo * s + e) as isize - pd as isize;
                                if yi < 0 || xi < 0 || yi >= h as isize || xi >= w as isize {
                                    continue;
                                }
                                want += x.data()[(ch * h + yi as usize) * w + xi as usize]
                                    * wt.data()[(ch * k + bb) * k + e];
                            }
                        }
                        want += bias;
                        let at = (ch * oh + y) * ow + xo;
                        assert_eq!(
                            got[at].to_bits(),
                            want.to_bits(),
                            "{c}x{h}x{w} k{k} s{s} p{pd} at {ch},{y},{xo}"
                        );
                    }
                }
            }
        }
    }

    /// The padded register-blocked path at every level gives the direct loop's bits
    /// (ragged rows, kernels 1 to 7, asymmetric padding, with and without bias, batch 2).
    #[test]
    fn padded_path_is_the_direct_loop_bit_for_bit() {
        let mut rng = Rng::new(31);
        // (n, c, h, w, kh, kw, ph, pw, bias)
        for &(n, c, h, w, kh, kw, ph, pw, bias) in &[
            (2, 5, 9, 70, 3, 3, 1, 1, true),
            (1, 3, 6, 31, 5, 5, 2, 2, false),
            (1, 4, 13, 97, 7, 7, 3, 3, true),
            (2, 2, 4, 33, 3, 5, 0, 2, true),
            (1, 3, 5, 40, 1, 1, 0, 0, false),
            (1, 2, 3, 8, 7, 7, 3, 3, true),
        ] {
            let x = rng.tensor(&[n, c, h, w]);
            let wt = rng.tensor(&[c, 1, kh, kw]);
            let b: Vec<f32> = (0..c).map(|_| rng.uniform()).collect();
            let b = bias.then_some(&b[..]);
            let p = Conv2dParams::hw((1, 1), (ph, pw)).groups(c);
            let g = conv2d_geom(&x, &wt, b, &p).unwrap();
            let len = n * c * g.out[1] * g.out[2];
            let mut want = vec![f32::NAN; len];
            depthwise_direct(x.data(), wt.data(), b, &g, &mut want);
            for isa in Isa::available() {
                let mut got = vec![f32::NAN; len];
                depthwise_at(isa, x.data(), wt.data(), b, &g, &mut got);
                for (i, (a, e)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(
                        a.to_bits(),
                        e.to_bits(),
                        "{isa:?} {n}x{c}x{h}x{w} k{kh}x{kw}: [{i}]"
                    );
                }
            }
        }
    }
}
